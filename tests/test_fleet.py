"""Multi-process integration tests: real daemons, a real router and recorder, real Zenoh on
127.0.0.1 with free ports, real MCAP files. Each test bounds every wait and stops every
process it started (see tests/fleetlib.py)."""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import time
from datetime import datetime, timedelta

import msgpack
import numpy as np
import pytest

from agentd.bus import wire
from agentd.config.mission import load_mission
from sim.batch.table41 import FORMULATIONS
from fleetlib import MISSIONS, POST_T50, ROOT, LocalFleet, agentd_argv, set_args, wait_for
from hoststall import StallMeter

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]

# The square swap on a 0.05 s clock (`agentd retime --period 0.05`: the committed per-tick
# problem), so that a flight lasts about 4 s: time to kill, inject and restart while it
# flies. (An earlier bare T = 0.05 with the T = 0.01 gamma made the consensus 25 times
# weaker per tick, and now and then left the fleet in a local minimum of the soft field.)
SWAP = MISSIONS / "swap-square-4.toml"
SWAP_SLOW = ("controller.T=0.05", "controller.gamma=22.5", "controller.u_min=-1", "controller.u_max=1",
             "sim.formation_tolerance_m=0.08")
# The swap on the 0.05 s clock in the default formulation (the separating planes, hard rows,
# the weights from convergence_time_s, move suppression) instead of the thesis's: it forms in
# about 100 ticks every time (4 of 4 in the batch simulator), where the thesis's soft field
# now and then stalls short of the formation (issue 13)
SWAP_DEFAULTS = ("controller.T=0.05", "controller.u_min=-1", "controller.u_max=1", "sim.formation_tolerance_m=0.08",
                 *FORMULATIONS["planes"], "avoidance.mode=hard", "controller.smoothing_s=0.3")  # the mission sets 0
POST = MISSIONS / "formation-4-post.toml"


@pytest.fixture
def fleets(tmp_path):
    made: list[LocalFleet] = []

    def make(mission, **kw) -> LocalFleet:
        f = LocalFleet(tmp_path, mission, **kw)
        made.append(f)
        return f.start()

    yield make
    for f in made:
        f.close()


def _run(argv, timeout_s=180):
    return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)


def _stats(tmp_path, agent_id) -> dict:
    return json.loads((tmp_path / f"{agent_id}.stats.json").read_text())


def _log_time(line: str, near_s: float) -> float:
    """Wall time (s since the epoch) of a daemon log line, stamped ``HH:MM:SS.mmm`` in local
    time without a date: on whichever of the days around ``near_s`` puts it nearest to
    ``near_s``, so that a line written across midnight from ``near_s`` is read right."""
    clock = datetime.strptime(line.split()[0], "%H:%M:%S.%f").time()
    day = datetime.fromtimestamp(near_s).date()
    stamps = [datetime.combine(day + timedelta(days=k), clock).timestamp() for k in (-1, 0, 1)]
    return min(stamps, key=lambda t: abs(t - near_s))


def test_log_time_reads_lines_across_midnight():
    before = datetime(2024, 3, 9, 23, 59, 59, 500000).timestamp()
    after = datetime(2024, 3, 10, 0, 0, 0, 200000).timestamp()
    assert _log_time("00:00:00.200 a1 INFO agentd: x", before) == pytest.approx(after)
    assert _log_time("23:59:59.500 a1 INFO agentd: x", after) == pytest.approx(before)
    assert _log_time("12:00:00.000 a1 INFO agentd: x", datetime(2024, 3, 9, 12, 0, 1).timestamp()) == pytest.approx(
        datetime(2024, 3, 9, 12).timestamp())


# --------------------------------------------------------------------------- launch


def test_launch_post_mission_records_and_the_replay_agrees(post_t50_flight):
    """`agentd launch` flies formation-4-post as 4 daemons through a router, records the
    bus, and the replay report made from the recording alone agrees with the live summary;
    every message a daemon published is in the recording."""
    # at T = 0.05 s (the mission retimed): at its own 100 Hz, 4 daemons and the router on 2
    # cores miss about 1 deadline in 10, and the thesis's per_step rows then come below D in
    # about 1 run in 4 (a daemon-timing finding the fault matrix and the benchmarks measure;
    # this test is about the recording and the replay). The flight is the session's, shared
    # with the Foxglove export's tests (tests/conftest.py).
    f = post_t50_flight
    rec, report, work = f["recording"], f["report_dir"], f["work"]
    assert f["returncode"] == 0, f["stderr"][-4000:]
    live = f["launch"]
    assert live["formation_reached"] and live["violation_ticks"] == 0
    assert live["min_distance_m"] >= 0.5  # D of the mission
    assert live["min_obstacle_clearance_m"] >= 0.5
    assert live["problems"] == []
    assert all(a["exit_status"] == 0 for a in live["per_agent"].values())

    metrics = json.loads((report / "metrics.json").read_text())
    fleet = metrics["fleet"]
    assert fleet["formation_reached"] is True
    assert fleet["steps_below_D"] == 0
    assert metrics["grid"]["formation_tick"] == live["formation_grid_tick"]
    # The live watcher closes a tick LAG ticks after the newest; an agent whose state of it
    # came later is placed at its older state. The recording holds every state, so the two
    # agree exactly when no tick closed stale; otherwise each of a pair moved at most
    # |u|max * T per stale tick, which bounds the difference of their distance.
    flown = load_mission(POST, list(POST_T50)).mpc.controller
    slack = 2 * float(np.max(np.abs(flown.u_max))) * flown.T * live["max_stale_ticks"] * math.sqrt(2)
    assert fleet["min_distance_m"] == pytest.approx(live["min_distance_m"], abs=2e-4 + slack), live["stale_agent_ticks"]
    assert abs(fleet["final_formation_error_m"] - live["formation_error_m"]) < 0.02 + 2 * slack
    assert fleet["deadline_misses"] == live["deadline_misses"]
    assert sorted(p.name for p in report.glob("*.png"))

    # every published message is in the recording, key by key
    from mcap.reader import make_reader

    with open(rec, "rb") as f:
        counts: dict[str, int] = {}
        for _schema, channel, _msg in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    for a in ("a1", "a2", "a3", "a4"):
        st = json.loads((work / f"{a}.stats.json").read_text())
        for kind, n in st["published"].items():
            key = f"dmpc/{live['fleet']}/agent/{a}/{kind}"
            assert counts.get(key, 0) == n, f"{key}: {counts.get(key, 0)} recorded, {n} published"
        assert n > 0


def test_launch_mesh_needs_no_router(tmp_path):
    """Peers find each other through explicit endpoints only (each daemon listens on its
    own port and connects to those before it): no router, no multicast."""
    rec = tmp_path / "mesh.mcap"
    r = _run(agentd_argv("launch", str(POST), "--zenoh", "mesh", "--until-formation", "--timeout", "60",
                         "--workdir", str(tmp_path), "--record", str(rec), "--quiet",
                         *set_args(POST_T50)))  # T = 0.05 s: see the recording test
    assert r.returncode == 0, r.stderr[-4000:]
    live = json.loads(r.stdout)
    assert live["formation_reached"] and live["violation_ticks"] == 0
    text = (tmp_path / "a3.toml").read_text()
    assert "multicast_scouting" not in text or "multicast_scouting = false" in text
    assert not (tmp_path / "router.log").exists()
    from agentd.tools.replay import load_recording

    counts = load_recording(str(rec)).message_counts
    assert all(counts.get(f"dmpc/{live['fleet']}/agent/{a}/state", 0) > 0 for a in ("a1", "a2", "a3", "a4")), counts


def test_launch_reports_a_timeout(tmp_path):
    """A formation that cannot be reached in time: exit status 3, and the summary says so."""
    r = _run(agentd_argv("launch", str(SWAP), "--until-formation", "--timeout", "1", "--quiet",
                         *set_args(SWAP_SLOW)))
    assert r.returncode == 3, r.stderr[-3000:]
    live = json.loads(r.stdout)
    assert not live["formation_reached"]
    assert any("timeout" in p for p in live["problems"])


# --------------------------------------------------------------------------- faults


def test_sigkill_one_daemon_then_restart_it(fleets, tmp_path):
    f = fleets(SWAP, mission_set=SWAP_SLOW, state_files=True, daemon={"lost_policy": "obstacle", "stale_clearance_m": 0.1})
    f.fly()
    time.sleep(1.5)
    f.assert_running()
    victim = "a2"
    last = f.watch._last[victim].position_m.copy()
    others = [a for a in f.ids if a != victim]

    def lost_lines():
        out = {}
        for a in others:
            m = [ln for ln in f.daemons[a].text().splitlines() if f"neighbour {victim} is LOST" in ln]
            if m:
                out[a] = _log_time(m[-1], t_kill)
        return out if len(out) == len(others) else None

    with StallMeter() as host:  # until every daemon has seen the kill
        t_kill = time.time()
        f.kill(victim)
        seen = wait_for(lost_lines, 5.0, f"every daemon to see {victim}'s token vanish")
    for a, t in seen.items():  # within 1 s, plus the longest stall of the host meanwhile
        assert t - t_kill < 1.0 + host.max_s, f"{a} saw {victim} vanish {t - t_kill:.3f} s after the kill ({host})"

    # the fleet flies on around the dead agent's last position, which nobody comes within D of
    time.sleep(3.0)
    f.assert_running()
    D = f.mission.mpc.avoidance.D
    for a in others:
        p = f.watch._last[a].position_m
        assert np.linalg.norm(p[:2] - last[:2]) >= D
    assert f.watch.violation_ticks == 0, f.watch.snapshot()

    # restart: it resumes where its plant was, its token comes back, it flies again
    f.start_daemon(victim, start="now")
    wait_for(lambda: victim in f.watch.alive, 30.0, f"{victim}'s token to come back")

    def rejoined():
        return all(
            any(f"neighbour {victim} is alive" in ln and _log_time(ln, t_kill) > t_kill for ln in f.daemons[a].text().splitlines())
            for a in others
        )

    wait_for(rejoined, 10.0, f"every daemon to see {victim} again")
    wait_for(lambda: f.watch.modes.get(victim) == "flying", 10.0, f"{victim} flying again")
    p0 = f.watch._last[victim].position_m
    # while it was dead its vehicle flew on, blind, on its last command until its watchdog
    # braked it; the restarted plant resumes there, and says how far that was
    blind = [ln for ln in f.daemons[victim].text().splitlines() if "flew on, blind" in ln]
    flown = float(blind[-1].rsplit("(", 1)[1].split(" m)")[0]) if blind else 0.0
    assert flown <= 2 ** 0.5 * 0.5 + 0.01, blind  # |u|max over x and y times the 0.5 s timeout (logged to 0.01 m)
    assert np.linalg.norm(p0 - last) < flown + 0.3, ("the restarted plant resumed far from where it was", flown)

    def reformed():
        s = f.watch.snapshot()
        return s["formation_error_m"] is not None and s["formation_error_m"] <= 0.08

    wait_for(reformed, 60.0, "the formation with the restarted agent")
    assert f.watch.violation_ticks == 0, f.watch.snapshot()
    codes = f.stop_daemons()
    assert all(c == 0 for c in codes.values()), codes
    links = _stats(tmp_path, "a1")["links"]
    assert victim in links


def _garbage(fleet: str) -> list[tuple[str, bytes]]:
    now = time.time()
    good = dict(type="state", v=wire.SCHEMA_VERSION, seq=10**6, tick=1, t=now, p=[0.0, 0.0, 1.0], vel=[0.0, 0.0, 0.0], off=[0.0, 0.0, 0.0],
                mode="flying", ctl=True, pseq=-1, ref=[0.0, 0.0, 1.0], hdg=0.0, u=[[0.0, 0.0, 0.0]], pred=[[0.0, 0.0, 1.0]],
                st="solved", solve=0.0, it=1, work=0.0, slack=0.0)
    k2 = wire.state_key(fleet, "a2")
    k3 = wire.state_key(fleet, "a3")
    out = [
        (k2, b"\xff\x00garbage\x93"),
        (k2, b""),
        (k2, msgpack.packb([1, 2, 3])),
        (k2, msgpack.packb({**good, "from": "a2", "p": "north"})),
        (k2, msgpack.packb({**good, "from": "a2", "p": [float("nan"), 0.0, 1.0]})),
        (k2, msgpack.packb({**good, "from": "a2", "vel": [1e400 if False else float("inf"), 0, 0]})),
        (k2, msgpack.packb({**good, "from": "a3"})),  # the id does not match the key
        (k2, msgpack.packb({**good, "from": "a2", "v": 99})),
        (k2, b"\x00" * (wire.MAX_PAYLOAD_BYTES + 10)),
        (k3, msgpack.packb({**good, "from": "a3", "u": [[0.0, 0.0, 0.0]] * 5000})),  # a plan too long
        (k3, msgpack.packb({**good, "from": "a3", "u": [[0.0, 0.0]]})),  # a plan's input of 2 axes
        (wire.state_key(fleet, "zz"), msgpack.packb({**good, "from": "zz"})),  # not an agent of the mission
        (wire.cmd_key(fleet, "land"), b"\x01\x02"),  # a broken command must not land anybody
        (wire.cmd_key(fleet, "land"), msgpack.packb(dict(type="cmd", v=wire.SCHEMA_VERSION, seq=1, t=now, cmd="start", offs={}, pts=[], speed=0.0,
                                                                  times=[], hdgs=[], why="", **{"from": "x"}))),
    ]
    return out


def test_malformed_payloads_are_dropped_and_counted(fleets, tmp_path):
    f = fleets(SWAP, mission_set=SWAP_DEFAULTS)
    junk = _garbage(f.fleet)
    time.sleep(0.5)  # the daemons' subscriptions have reached the router
    for key, payload in junk:  # before the start ...
        f.session.put(key, payload)
    f.fly()
    for _ in range(5):  # ... and while flying
        time.sleep(0.3)
        for key, payload in junk:
            f.session.put(key, payload)
    snap = f.wait_formation(60.0)
    assert snap["violation_ticks"] == 0
    assert set(snap["modes"].values()) <= {"flying"}, snap["modes"]  # nobody landed on a broken command
    f.stop_daemons()
    reasons = {}
    for a in f.ids:
        st = _stats(tmp_path, a)
        for r, n in st["drops"]["by_reason"].items():
            reasons[r] = reasons.get(r, 0) + n
    # every daemon but a2 sees the a2 garbage; every one sees the rest
    for r in ("not_msgpack", "not_a_map", "bad_field", "non_finite", "sender_mismatch", "bad_version", "too_large",
              "unknown_sender", "bad_key"):
        assert reasons.get(r, 0) > 0, (r, reasons)
    a1 = _stats(tmp_path, "a1")["drops"]["by_reason"]
    assert a1["sender_mismatch"] == 6  # once before the start and five times in flight


def test_formation_change_command_reforms_the_fleet(fleets, tmp_path):
    f = fleets(POST)
    f.fly()
    f.wait_formation(30.0)
    new = {"a1": [0.0, 0.0, 0.0], "a2": [1.2, 0.0, 0.0], "a3": [2.4, 0.0, 0.0], "a4": [3.6, 0.0, 0.0]}  # a line
    offs = tmp_path / "line.toml"
    offs.write_text("[offsets]\n" + "".join(f"{k} = {v}\n" for k, v in new.items()))
    r = _run(agentd_argv("cmd", "--fleet", f.fleet, "--connect", f.endpoint, "formation", str(offs)), 30)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["subscribers_matched"] and sorted(out["agents_alive"]) == sorted(f.ids)

    def reformed():
        f.assert_running()
        last = f.watch._last
        if not all(np.allclose(last[a].offset_m, new[a]) for a in f.ids):
            return False
        z = np.array([last[a].position_m - last[a].offset_m for a in f.ids])
        return float(np.linalg.norm(z[:, None] - z[None], axis=-1).max()) <= f.mission.sim.formation_tolerance_m

    wait_for(reformed, 60.0, "the line formation")
    assert f.watch.violation_ticks == 0
    codes = f.stop_daemons()
    assert all(c == 0 for c in codes.values()), codes


def test_hold_and_land_commands(fleets, tmp_path):
    f = fleets(SWAP, mission_set=SWAP_SLOW)
    f.fly()
    time.sleep(1.0)
    f.command("hold")
    wait_for(lambda: set(f.watch.modes.values()) == {"hold"}, 5.0, "every daemon in hold")
    time.sleep(0.5)  # the watcher's positions lag a few ticks behind the modes
    p0 = {a: f.watch._last[a].position_m.copy() for a in f.ids}
    time.sleep(0.5)
    for a in f.ids:
        assert np.linalg.norm(f.watch._last[a].position_m - p0[a]) < 1e-9, f"{a} moved while holding"
    f.command("land")
    wait_for(lambda: set(f.watch.modes.values()) == {"land"}, 5.0, "every daemon landing")
    wait_for(lambda: all(f.watch._last[a].position_m[2] <= 1e-9 for a in f.ids), 10.0, "every vehicle on the ground")
    f.command("start")  # refused once landed
    time.sleep(0.5)
    assert set(f.watch.modes.values()) == {"land"}
    assert all(c == 0 for c in f.stop_daemons().values())
    assert re.search(r"start from test refused", f.daemons["a1"].text())


# --------------------------------------------------------------------------- PX4 over MAVLink


def _setpoint_gap_bound_s(live: dict, agent: str) -> float:
    """The longest hole allowed in an agent's offboard setpoint stream in an `agentd launch`
    summary: 0.1 s (two periods of the 20 Hz stream), plus the longest stall the launch's
    host probe saw, plus the daemon's longest tick (the stream's thread shares the process,
    and the interpreter, with the tick: on a loaded host a tick delays a setpoint by as much);
    and always below half of PX4's offboard-loss timeout (1 s), the limit that matters."""
    work_ms = live["per_agent"][agent]["tick_work_ms"]["max"] or 0.0
    return min(0.5, 0.1 + (live["host_stall_max_ms"] + work_ms) / 1e3)


def _side_by_side(tmp_path, fleets: dict[str, list[str]]) -> dict[str, tuple[str, str, int]]:
    """Launch formation-4-post (at T = 0.05 s) once per entry of ``fleets`` (name -> launch
    flags), all at once, each on its own router and ports, to the formation; (stdout,
    stderr, exit status) per name. A launch that outlives its time is killed with every
    process it started."""
    runs = {}
    for name, flags in fleets.items():
        argv = agentd_argv("launch", str(POST), *flags, "--until-formation", "--timeout", "90",
                           "--workdir", str(tmp_path / name), "--quiet", *set_args(POST_T50))
        runs[name] = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                      start_new_session=True)
    results = {}
    try:
        for name, p in runs.items():
            results[name] = (*p.communicate(timeout=240), p.returncode)
    finally:
        for p in runs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.communicate()
    return results


def test_post_mission_flown_through_px4_emulators(tmp_path):
    """4 daemons with the real MAVLink driver against 4 PX4-like emulators (one per agent,
    UDP on 127.0.0.1): take-off, offboard, the formation, no tick below D; and the same
    with the MAVSDK driver (a mavsdk_server per daemon). The two fleets fly side by side,
    each on its own router and ports, as the dynamic fleets below: most of a launch is the
    emulated vehicles' arming and climb, and the setpoint gaps are judged against the
    host's own stalls."""
    results = _side_by_side(tmp_path, {d: ["--driver", d, "--emulate"] for d in ("mavlink", "mavsdk")})
    for driver, (out, err, code) in results.items():
        assert code == 0, (driver, err[-4000:])
        live = json.loads(out)
        assert live["formation_reached"] and live["violation_ticks"] == 0, driver
        assert live["min_distance_m"] >= 0.5 and live["min_obstacle_clearance_m"] >= 0.5, driver
        assert all(a["exit_status"] == 0 for a in live["per_agent"].values()), driver
        for a in ("a1", "a2", "a3", "a4"):
            emu = live["emulators"][a]
            assert emu["setpoints"] > 0 and emu["failsafes"] == 0, (driver, a, emu)  # the offboard stream was never lost
            assert emu["max_setpoint_gap_s"] < _setpoint_gap_bound_s(live, a), (driver, a, emu, live["per_agent"][a])


def test_post_mission_with_dynamics_in_the_daemons_and_in_the_px4_emulators(tmp_path):
    """The 12-state quadrotor with its feedback-linearising controller, twice: as the
    daemons' own plant (`--driver dynamic`) and inside 4 PX4-like emulators flown over
    MAVLink (`--emulate-plant dynamic`). Both reach the formation with no tick below D.
    The two fleets fly side by side, each on its own router and ports (most of a launch is
    the emulated vehicles' arming and climb, not CPU)."""
    results = _side_by_side(tmp_path, {"dynamic": ["--driver", "dynamic"],
                                       "px4-dynamic": ["--driver", "mavlink", "--emulate", "--emulate-plant", "dynamic"]})
    for name, (out, err, code) in results.items():
        assert code == 0, (name, err[-4000:])
        live = json.loads(out)
        assert live["formation_reached"] and live["violation_ticks"] == 0, name
        assert live["min_distance_m"] >= 0.5 and live["min_obstacle_clearance_m"] >= 0.5, name
        if "emulators" in live:
            for a, e in live["emulators"].items():
                assert e["failsafes"] == 0 and e["max_setpoint_gap_s"] < _setpoint_gap_bound_s(live, a), (name, a, e)
    bad = _run(agentd_argv("launch", str(POST), "--emulate-plant", "dynamic"), 60)
    assert bad.returncode == 2 and "--emulate-plant needs --emulate" in bad.stderr


# --------------------------------------------------------------------------- Parrot Bebop 2 over ARSDK3


@pytest.mark.timeout(300)
def test_three_bebop_anchor_mission_flown_through_bebop_emulators(tmp_path):
    """The thesis's 3-Bebop experiment (one uncontrolled anchor, the directed graph, the
    room bounds, T = 0.1 s) flown by 3 daemons with the real ARSDK3 driver against 3 Bebop
    emulators, whose true poses come back over the bus as the motion-capture poses. 12 s of
    its 131 s approach (the batch simulator flies it to the formation: test_scenarios):
    the daemons' formation error follows the batch simulator's at the same time, no tick
    and no instant of the true motion below D or outside the room, and the PCMD stream at
    25 ms under the daemons' load."""
    from sim.batch.trial import run_trial

    work = tmp_path / "work"
    mission = MISSIONS / "bebop-3-anchor.toml"
    flight_s = 12.0
    r = _run(agentd_argv("launch", str(mission), "--driver", "bebop", "--emulate", "--duration", str(flight_s),
                         "--workdir", str(work), "--quiet"), 200)
    assert r.returncode == 0, r.stderr[-4000:]
    live = json.loads(r.stdout)
    assert live["violation_ticks"] == 0 and live["min_distance_m"] >= 0.5  # (deadline misses are a benchmark figure)
    assert live["violation_s_continuous"] == 0 and live["min_distance_continuous_m"] >= 0.5, live["problems"]
    assert live["truth_judged_s"] > 0.9 * flight_s and not live["workspace_excursion_continuous_m"]
    m = load_mission(mission, [f"sim.max_steps={int(flight_s / 0.1)}", "sim.settle_s=0"])
    batch = run_trial(m, 1)
    # the batch simulator: 2.67 m at the start, 2.16 m after 12 s (2.12 m after 20 s, 1.99 m
    # after 30 s, 1.72 m after 40 s; the daemons were measured at 1.76 m then)
    assert abs(live["formation_error_m"] - batch.formation_error_m[-1]) < 0.25, (live["formation_error_m"],
                                                                                 batch.formation_error_m[-1])
    assert live["formation_error_m"] < 0.85 * batch.formation_error_m[0]  # on its way: the batch is at 0.79
    # 25 ms +- 5 ms, widened by the longest stall the launch's host probe saw (6 processes
    # share the cores; a stall moves one PCMD late and the next catches up on the 25 ms grid;
    # the sender and the receiver can each be stalled, so a period strays by up to two), and
    # by the probe's threshold: a stall shorter than that goes unseen (measured: periods of
    # 18.5-19.7 ms with no stall seen, on main before and after issue 16's changes alike)
    from agentd.tools.launch import HostProbe

    stall_ms = 2 * live["host_stall_max_ms"] + 1e3 * HostProbe().threshold_s
    for a, emu in live["emulators"].items():
        per = emu["pcmd_period_ms"]
        assert per is not None and per["count"] > 0.8 * flight_s / 0.025, (a, per)
        assert abs(per["median"] - 25.0) < 1.0, (a, per)  # the grid itself: a stall cannot move the median
        assert 20.0 - stall_ms <= per["p1"] and per["p99"] <= 30.0 + stall_ms, (a, per, stall_ms)
