"""Fault injection: the [faults] mission table, the receiving side's loss/delay/partition
(on a real Zenoh session), the driver dropout wrapper, the batch simulator's faulty links,
and the fault matrix flown by real daemons (each case: no pair below D, re-formed after
the fault, nothing missing from the recording)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from agentd.bus import wire
from agentd.bus.fleet import FleetBus
from agentd.tools.fault_matrix import CASES, MISSIONS, recording_gaps, run_case
from agentd.config.faults import FaultSettings, LinkFaults, Partition
from agentd.config.machine_settings import DaemonSettings, ZenohSettings
from drivers.kinematic import KinematicDriverSettings
from agentd.config.mission import MissionError, load_mission, mission_to_dict, parse_mission
from agentd.bus.transport import open_session
from drivers.faulty import FaultyDriver
from drivers.kinematic import KinematicDriver
from fleetlib import MISSIONS as MISSION_DIR
from fleetlib import wait_for
from sim.batch.trial import run_trial

POST = MISSION_DIR / "formation-4-post.toml"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --------------------------------------------------------------------------- the table


def test_faults_table_loads_roundtrips_and_names_bad_keys():
    m = load_mission(POST, ["faults.drop_rate=0.2", "faults.delay_s=0.1", "faults.jitter_s=0.05",
                            'faults.partitions=[{a="a1", b="a2", start_s=1.0, duration_s=2.0}]',
                            'faults.clock_offsets=[{agent="a3", offset_s=-0.05}]',
                            'faults.driver_dropouts=[{agent="a4", start_s=0.5}]'])
    f = m.faults
    assert f.network and f.any and f.partitioned("a2", "a1", 1.5) and not f.partitioned("a1", "a2", 3.0)
    assert f.clock_offset_s("a3") == -0.05 and f.clock_offset_s("a1") == 0.0
    assert f.driver_out("a4", 1.4) and not f.driver_out("a4", 1.5) and f.last_end_s() == 3.0
    assert parse_mission(mission_to_dict(m), m.source) == m
    assert not load_mission(POST).faults.any  # off by default
    bad = {
        "faults.drop_rate=1.5": "faults.drop_rate",
        "faults.jitter_s=0.2": "faults.jitter_s",  # more than delay_s
        'faults.partitions=[{a="a1", b="a9"}]': "faults.partitions[0].b",
        'faults.partitions=[{a="a1", b="a1"}]': "faults.partitions[0].b",
        'faults.crashes=[{agent="a1", duration_s=-1}]': "faults.crashes[0].duration_s",
        'faults.clock_offsets=[{agent="a1"}, {agent="a1", offset_s=0.1}]': "faults.clock_offsets[1].agent",
        "faults.loss=0.2": "faults.loss",
    }
    for ov, key in bad.items():
        with pytest.raises(MissionError) as e:
            load_mission(POST, [ov])
        assert e.value.key == key and str(POST) in str(e.value), (ov, str(e.value))


def test_link_faults_are_seeded_and_at_the_asked_rate():
    f = FaultSettings(drop_rate=0.2, delay_s=0.1, jitter_s=0.05, seed=7)
    a, b = LinkFaults(f, "a1", 0), LinkFaults(f, "a1", 0)
    va = [a.admit("a2", 1.0) for _ in range(10000)]
    assert va == [b.admit("a2", 1.0) for _ in range(10000)]  # the same stream every run
    drops = sum(v == "drop" for v, _ in va)
    assert 1800 < drops < 2200 and a.dropped["fault_loss"] == drops
    delays = np.array([d for v, d in va if v == "deliver"])
    assert delays.min() >= 0.05 - 1e-12 and delays.max() <= 0.15 + 1e-12 and abs(delays.mean() - 0.1) < 0.005
    other = LinkFaults(f, "a2", 1)
    assert [other.admit("a1", 1.0) for _ in range(50)] != va[:50]  # each receiver draws its own
    windowed = LinkFaults(FaultSettings(drop_rate=1.0, start_s=2.0, duration_s=1.0), "a1")
    assert windowed.admit("a2", 1.9) == ("deliver", 0.0) and windowed.admit("a2", 2.5)[0] == "drop"
    assert windowed.admit("a2", 3.0) == ("deliver", 0.0)
    cut = LinkFaults(FaultSettings(partitions=(Partition("a1", "a2", 0.0, 1.0),)), "a1")
    assert cut.admit("a2", 0.5) == ("drop", "fault_partition") and cut.admit("a3", 0.5) == ("deliver", 0.0)


# --------------------------------------------------------------------------- the daemon's side


def test_bus_drops_delays_and_cuts_real_messages():
    """A FleetBus with injected faults on a real Zenoh session, fed by a real peer."""
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    rx = open_session(ZenohSettings(listen=(ep,)), what="receiver")
    tx = open_session(ZenohSettings(connect=(ep,)), what="sender")
    flight = {"t": None}
    faults = FaultSettings(drop_rate=0.5, delay_s=0.2, partitions=(Partition("a1", "a3", 0.0, 100.0),), seed=3)
    bus = FleetBus(rx, "f", "a1", ["a1", "a2", "a3"]).open()
    try:
        bus.inject(LinkFaults(faults, "a1", 0), lambda: flight["t"])
        import zenoh

        block = zenoh.CongestionControl.BLOCK  # the test's own sender loses nothing
        pubs = {a: tx.declare_publisher(wire.state_key("f", a), congestion_control=block) for a in ("a2", "a3")}
        wait_for(lambda: pubs["a2"].matching_status.matching, 5.0, "a subscriber")

        def put(a, seq):
            pubs[a].put(wire.encode(wire.StateMsg(sender=a, seq=seq, tick=seq, stamp_s=time.time(), position_m=np.zeros(3),
                                                  velocity_m_s=np.zeros(3), offset_m=np.zeros(3), mode="flying", controlled=True)))

        put("a2", 0)  # before the fleet is started: no faults
        wait_for(lambda: bus.snapshot()["a2"].state is not None, 5.0, "the first state")
        flight["t"] = 1.0
        t_put = time.monotonic()
        put("a2", 1)
        wait_for(lambda: bus.snapshot()["a2"].state.seq == 1 or bus.drops.snapshot()["total"], 5.0, "the first state in flight")
        if bus.links()["a2"][0] == 2:  # (unless the seeded draw dropped it)
            assert time.monotonic() - t_put >= 0.19  # held back 0.2 s
        for k in range(2, 201):
            put("a2", k)
            put("a3", k)
        def accounted() -> int:  # every message of a2: delivered (once released) or dropped
            bus.snapshot()  # releases the held-back messages that are due
            by = bus.drops.snapshot()["by_reason"]
            return bus.links().get("a2", (0,))[0] + by.get("fault_loss", 0) + by.get("old_tick", 0)

        wait_for(lambda: accounted() == 201 and bus.drops.snapshot()["by_reason"].get("fault_partition") == 199,
                 5.0, "every state delivered or dropped")
        snap = bus.snapshot()
        assert snap["a3"].state is None  # the cut link delivered nothing
        by = bus.drops.snapshot()["by_reason"]
        assert 70 < by["fault_loss"] < 130, by  # half of 200, seeded
        assert snap["a2"].state.seq > 150
    finally:
        bus.close()
        tx.close()
        rx.close()


def test_faulty_driver_drops_commands_and_reports_unhealthy():
    out = {"v": False}
    inner = KinematicDriver(KinematicDriverSettings(command_timeout_s=0.3), (0.0, 0.0, 1.0))
    d = FaultyDriver(inner, lambda: out["v"])
    with d:
        d.send_velocity(np.array([1.0, 0.0, 0.0]))
        time.sleep(0.1)
        before = d.state()
        assert before.healthy and before.position_m[0] > 0.05
        out["v"] = True
        time.sleep(0.1)
        during = d.state()
        assert not during.healthy and "dropout" in during.detail
        assert np.allclose(during.position_m, before.position_m)  # the last state from before, frozen
        d.send_velocity(np.array([0.0, 1.0, 0.0]))
        d.hold()
        assert d.dropped_commands == 2
        time.sleep(0.6)  # the vehicle's own watchdog braked meanwhile
        out["v"] = False
        after = d.state()
        assert after.healthy and abs(after.velocity_m_s[0]) < 1e-9 and abs(after.position_m[1]) < 1e-9
        d.land()
        time.sleep(2.5)
        assert not d.state().flying


# --------------------------------------------------------------------------- the batch simulator


_PLANES_UNDER_DELAY = pytest.mark.xfail(
    strict=True, reason="measured: the separating planes keep the plan in force while a neighbour's plan in force is "
    "unknown and the shifted plan does not keep clear of all it may fly (docs/safety.md, 'Ticks that miss their "
    "deadline'); with every message 1-3 ticks late that is every tick, and the swap never leaves its start (2.0 m "
    "apart after 60 s with real daemons too). Safe, not live: the planes' argument needs messages within a tick")


@pytest.mark.parametrize("mission", sorted(MISSIONS))
@pytest.mark.parametrize("case", [c for c in CASES if "SIGKILL" not in c])
def test_batch_simulator_flies_the_faults(mission, case, request):
    if (mission, case) == ("swap-planes", "delay 100 +- 50 ms"):
        request.applymarker(_PLANES_UNDER_DELAY)
    name, base = MISSIONS[mission]
    c = CASES[case]
    m = load_mission(MISSION_DIR / name, base + c.mission_set + ("sim.max_steps=600",))
    daemon = DaemonSettings(unhealthy_policy="hold")
    r = run_trial(m, 1, daemon=daemon)  # the settle period after the formation counts too
    assert r.violation_steps() == 0, (mission, case, r.min_pair_distance_m())
    assert r.violation_steps_continuous() == 0, (mission, case, r.min_pair_distance_continuous_m())
    assert r.reached_step is not None, (mission, case, r.formation_error_m[-1])
    if m.faults.network and (m.faults.drop_rate or m.faults.partitions):
        assert r.messages_dropped > 0


_CRASH_AT_PX4_TIMEOUT = pytest.mark.xfail(
    strict=True, reason="measured: with PX4's 1 s offboard-loss timeout the blind a2 brings the swap to 0.367 m < D "
    "(16 ticks) although the neighbours know the 1 s (blind_flight_s): the growing silent clearance cannot be "
    "outrun by agents capped at the same speed; issue 13 (avoidance safe by construction) owns it")


@pytest.mark.parametrize("mission,timeout_s", [
    ("post", 0.5), ("swap", 0.5),  # the simulated drivers' own command_timeout_s
    ("post", 1.0), pytest.param("swap", 1.0, marks=_CRASH_AT_PX4_TIMEOUT),  # PX4's deployed COM_OF_LOSS_T
])
def test_batch_simulator_flies_a_crash(mission, timeout_s):
    """The simulator's stand-in for a SIGKILLed daemon: it publishes nothing, its vehicle
    flies on, blind, on its last command until its watchdog brakes it, the others treat it
    as lost (lost_policy obstacle); then it comes back. The neighbours are told the
    vehicles' timeout (blind_flight_s = the timeout)."""
    name, base = MISSIONS[mission]
    m = load_mission(MISSION_DIR / name, base + ('faults.crashes=[{agent="a2", start_s=0.5, duration_s=1.5}]', "sim.max_steps=600"))
    r = run_trial(m, 1, vehicle_timeout_s=timeout_s, daemon=DaemonSettings(blind_flight_s=timeout_s))
    k0, k1 = int(round(0.5 / r.T_s)), int(round(2.0 / r.T_s))
    kb = k0 - 1 + int(round(timeout_s / r.T_s))  # its last command, of step k0 - 1, counts toward the timeout
    last = r.commands_m_s[k0 - 1, 1]
    assert np.linalg.norm(last) > 0.05  # it was flying when it crashed
    assert np.allclose(r.commands_m_s[k0:kb, 1], last)  # blind on its last command
    assert np.allclose(r.commands_m_s[kb:k1, 1], 0.0)  # then braked by its own watchdog
    assert r.violation_steps() == 0 and r.violation_steps_continuous() == 0, r.min_pair_distance_continuous_m()
    assert r.reached_step is not None and r.formation_error_m[k1] > r.tolerance_m  # re-formed after the crash


@pytest.mark.parametrize("crash_s", [0.5, 0.8])
def test_the_default_planes_keep_d_through_the_crash_the_thesis_rows_do_not(crash_s):
    """The swap's open crash case (PX4's 1 s offboard-loss timeout, a2 SIGKILLed) in the
    default formulation: the separating planes keep D on the true motion where the
    mission's own thesis rows come to 0.36 and 0.30 m. Measured, not guaranteed: a lost
    neighbour is outside the planes' argument (docs/safety.md, condition 5)."""
    crash = (f'faults.crashes=[{{agent="a2", start_s={crash_s}, duration_s=1.5}}]', "sim.max_steps=600")
    daemon = DaemonSettings(blind_flight_s=1.0)

    def fly(mission: str):
        name, base = MISSIONS[mission]
        return run_trial(load_mission(MISSION_DIR / name, base + crash), 1, vehicle_timeout_s=1.0, daemon=daemon)

    assert fly("swap").violation_steps_continuous() > 0  # the case is the open one (else this test shows nothing)
    r = fly("swap-planes")
    assert r.violation_steps() == 0 and r.violation_steps_continuous() == 0, r.min_pair_distance_continuous_m()
    assert r.reached_step is not None and r.reached_step * r.T_s > crash_s + 1.5  # re-formed after the crash


def test_hold_waits_until_a_silent_neighbours_blind_flight_can_be_over():
    """stale_policy / lost_policy = hold: a neighbour gone silent is kept clear of as an
    obstacle (with the silent clearance) while its vehicle may still fly on, blind, on its
    last setpoint (blind_flight_s after its last message); only then does the agent hover.
    (Found by the fault matrix's driver dropout in the default formulation: hovering
    agents let a2's blind vehicle come to 0.481 m.)"""
    from agentd.agent.neighbors import blind_flight_ticks, judge_neighbour, silent_clearance_m

    d = DaemonSettings(stale_policy="hold", lost_policy="hold", blind_flight_s=0.5, stale_limit_ticks=5)
    T, mpt = 0.05, 0.05
    blind = blind_flight_ticks(d, T)
    assert blind == 11
    for lost, age in ((False, 6), (False, blind), (True, 1), (True, blind)):
        v = judge_neighbour(lost, age, d, mpt, T)
        assert (v.policy, v.reason) == ("obstacle", "lost" if lost else "stale"), (lost, age)
        assert v.avoid and not v.use_plan and v.clearance_m == pytest.approx(silent_clearance_m(age, mpt, d, T))
    for lost in (False, True):
        v = judge_neighbour(lost, blind + 1, d, mpt, T)
        assert v.policy == "hold" and not v.avoid
    assert judge_neighbour(False, 5, d, mpt, T).policy is None  # not stale yet: its plan is used
    # the other policies are as they were
    other = DaemonSettings(stale_policy="obstacle", lost_policy="land", blind_flight_s=0.5)
    assert judge_neighbour(True, 1, other, mpt, T).policy == "land"
    assert judge_neighbour(False, 6, other, mpt, T).policy == "obstacle"


def _blind_swap(policy: str):
    name, base = MISSIONS["swap"]
    m = load_mission(MISSION_DIR / name, base + CASES["link a1-a2 cut 5 s"].mission_set + ("sim.max_steps=300",))
    return m, run_trial(m, 1, daemon=DaemonSettings(stale_policy=policy))


def test_both_stale_policies_keep_a_blind_pair_apart_in_the_swap():
    """The link a1-a2 cut for 5 s in the square swap, both ends blind and still flying.
    Without the aged clearance, "obstacle" (the silent neighbour taken for a fixed
    obstacle) let the pair come to 0.17 m, which made "hold" the default; with the
    clearance growing with the data's age both keep D (measured 0.536 and 0.565 m), and
    the default re-forms."""
    for policy in ("obstacle", "hold"):
        m, r = _blind_swap(policy)
        assert r.min_pair_distance_m() >= m.mpc.avoidance.D, policy
        if policy == "hold":
            assert r.reached_step is not None


@pytest.mark.xfail(strict=True, reason="since the thesis's rows have a slack each again (a1305d6), the blind pair "
                   "under the non-default stale_policy = obstacle stays in a local minimum (formation error 2.76 m "
                   "after 300 and 600 steps; with the shared slack it re-formed at step 125)")
def test_the_obstacle_stale_policy_re_forms_the_blind_swap():
    _m, r = _blind_swap("obstacle")
    assert r.reached_step is not None


def test_the_aged_clearance_grows_past_the_first_tick():
    from agentd.agent.neighbors import aged_clearance_m

    assert aged_clearance_m(0, 0.05) == aged_clearance_m(1, 0.05) == 0.0  # every message is a tick old
    assert aged_clearance_m(3, 0.05) == pytest.approx(0.1)


def test_no_faults_is_the_perfect_link():
    name, base = MISSIONS["post"]  # the matrix's T = 0.05 s: the same test in a third of the steps
    a = run_trial(load_mission(MISSION_DIR / name, base), 1)
    b = run_trial(load_mission(MISSION_DIR / name, base + ("faults.seed=5",)), 1)  # a table with nothing on: the same flight
    assert a.reached_step == b.reached_step == 37 and np.array_equal(a.positions_m, b.positions_m)


# --------------------------------------------------------------------------- real daemons


def test_recording_gaps_counts_missing_and_restarts(tmp_path):
    from agentd.runtime.recorder import McapRecorder

    path = tmp_path / "r.mcap"
    rec = McapRecorder(str(path), metadata={"fleet": "f"})

    def put(a, seq, t):
        msg = wire.StateMsg(sender=a, seq=seq, tick=seq, stamp_s=t, position_m=np.zeros(3), velocity_m_s=np.zeros(3),
                            offset_m=np.zeros(3), mode="flying", controlled=True)
        rec.add(wire.state_key("f", a), wire.encode(msg), int(t * 1e9))

    t = 1000.0
    for s in (0, 1, 2, 4, 5):  # 3 is missing
        put("a1", s, t := t + 0.1)
    for s in (0, 1, 2, 0, 1):  # a restart: two runs, nothing missing
        put("a2", s, t := t + 0.1)
    rec.close()
    total, missing, per = recording_gaps(path, ("a1", "a2"))
    assert total == 10 and missing == 1 and per[wire.state_key("f", "a1")] == 1


#: the cases the matrix is known to fail, each with what was measured; not strict, since
#: real daemons on a shared machine do not fail every run (an unexpected pass shows as XPASS)
_KNOWN_UNSAFE = {
    ("swap", "a2 SIGKILLed 1 s"): "with PX4's 1 s offboard-loss timeout the dead a2 flies on for 1 s and the swap "
    "comes below D on the true motion in 3 of 4 runs measured (closest 0.408-0.437 m; `agentd fault-matrix --repeat 3` "
    "and one make test run; the tick watcher saw 0.474-0.589 m) and at 0.367 m in the batch simulator (strict there); "
    "issue 13 (avoidance safe by construction) owns it",
}


@pytest.mark.slow
@pytest.mark.timeout(200)
@pytest.mark.parametrize("mission,case", [
    pytest.param(m, c, marks=pytest.mark.xfail(strict=False, reason=_KNOWN_UNSAFE[(m, c)])) if (m, c) in _KNOWN_UNSAFE
    else (m, c) for c in CASES for m in sorted(MISSIONS)
    if m != "swap-planes" or c == "a2 SIGKILLed 1 s"])  # the default formulation: the case the thesis's rows fail
def test_fault_matrix(tmp_path, mission, case):
    """One case of the matrix with real daemons, router and recorder on loopback."""
    r = run_case(mission, CASES[case], tmp_path, timeout_s=30.0)  # once: nothing is retried
    print(f"\n{mission} / {case}: {r.outcome}, closest pair {r.min_distance_m} m at ticks, "
          f"{r.min_distance_continuous_m} m on the true motion ({r.truth_judged_s} s judged), re-formed "
          f"{r.time_to_reform_s} s after the fault, {r.fault_drops} dropped by the fault, {r.recording_gaps} of "
          f"{r.recorded} missing from the recording")
    # safety first, whatever else happened: at the ticks and on the vehicles' true motion
    assert r.violation_ticks == 0 and r.min_distance_m >= 0.5, r.problems
    assert r.min_obstacle_clearance_m is None or r.min_obstacle_clearance_m >= 0.5
    assert r.violation_s_continuous == 0 and r.min_distance_continuous_m is not None, r.problems
    assert r.min_distance_continuous_m >= 0.5, r.problems
    assert r.truth_judged_s > 2.0, r.problems  # the referee saw the flight
    assert r.recorded > 100 and r.recording_gaps == 0, r.problems
    if r.outcome == "stalled" and mission == "swap":
        # Safe, but not re-formed within the timeout: the soft avoidance field's local minimum
        # in the square swap (about 1 run in 8 after a fault). Not retried and not hidden: it
        # shows as xfailed with this reason, and `agentd fault-matrix --repeat N` measures the
        # rate (docs/results/faults.md). Issue 13 (deadlock resolution) owns it.
        pytest.xfail(f"swap / {case} stalled safely without re-forming (known local minimum, issue 13)")
    assert r.formation_reached and r.time_to_reform_s is not None, r.problems
    assert r.passed, r.problems
    if "loss" in case or "cut" in case:
        assert r.fault_drops > 0
    if "driver out" in case:
        # a2's daemon withheld its state while its vehicle flew blind (never its stale
        # position as if fresh), and the watcher judged the blind flight by the true pose
        ticks, poses = _blind_flight(tmp_path / "fleet.mcap", "a2")
        T = load_mission(MISSION_DIR / MISSIONS[mission][0], MISSIONS[mission][1]).mpc.controller.T
        assert max(np.diff(ticks)) >= 0.8 / T, "a2 published states through its dropout"
        assert poses >= 0.8 / T and r.pose_ticks >= 0.8 / T, (poses, r.pose_ticks)
    if "SIGKILL" in case:
        # a2's daemon died at 0.5 s of flight; its vehicle process flew on, blind, on the last
        # command until its own 1 s timeout, and the referee saw all of it
        t, p = _truth(tmp_path / "fleet.mcap", "a2")
        # 100 Hz, but a loaded 2-core host may starve the vehicle process for as long as it stalls
        allowed_s = 0.1 + 2e-3 * r.host_stall_max_ms
        assert t.size and np.max(np.diff(t)) < allowed_s, ("gaps in a2's truth stream", np.max(np.diff(t)), allowed_s)
        stamps = _state_stamps(tmp_path / "fleet.mcap", "a2")
        gap = int(np.argmax(np.diff(stamps)))
        dead_from, dead_to = stamps[gap], stamps[gap + 1]  # a2's daemon published nothing in between
        assert dead_to - dead_from > 0.9
        assert t[0] < dead_from and t[-1] > dead_to  # the referee's view spans the whole blind flight
        blind = p[(t > dead_from) & (t < dead_from + 0.8)]
        assert np.linalg.norm(blind[-1] - blind[0]) > 0.05, "a2's vehicle did not fly on after its daemon was killed"


def _blind_flight(path, agent):
    """(ticks of the agent's states, number of its true poses) in a recording."""
    from mcap.reader import make_reader

    ticks, poses = [], 0
    with open(path, "rb") as f:
        for _s, ch, msg in make_reader(f).iter_messages(log_time_order=True):
            p = wire.parse_agent_key(ch.topic)
            if p is None or p[1] != agent:
                continue
            if p[2] == "state":
                ticks.append(wire.decode(msg.data, "state", agent).tick)
            elif p[2] == "mocap":
                poses += 1
    return sorted(ticks), poses


def _truth(path, agent):
    """(times (S,), positions (S, 3)) of the agent's truth stream in a recording."""
    from mcap.reader import make_reader

    ts, ps = [], []
    with open(path, "rb") as f:
        for _s, ch, msg in make_reader(f).iter_messages(log_time_order=True):
            p = wire.parse_agent_key(ch.topic)
            if p is not None and p[1] == agent and p[2] == "truth":
                m = wire.decode(msg.data, "truth", agent)
                ts.append(m.stamp_s)
                ps.append(m.position_m)
    return np.asarray(ts), np.asarray(ps).reshape(-1, 3)


def _state_stamps(path, agent):
    """Sorted stamps (s) of the agent's published states in a recording."""
    from mcap.reader import make_reader

    out = []
    with open(path, "rb") as f:
        for _s, ch, msg in make_reader(f).iter_messages(log_time_order=True):
            p = wire.parse_agent_key(ch.topic)
            if p is not None and p[1] == agent and p[2] == "state":
                out.append(wire.decode(msg.data, "state", agent).stamp_s)
    return np.sort(np.asarray(out))


def test_a_fleet_stalled_by_a_late_link_says_why_and_what_to_do(tmp_path):
    """The default formulation over a link that delivers every message 2-3 ticks late keeps
    its plans in force (safe, not live: docs/safety.md, "An unknown neighbour"): real
    daemons, the mission's delay fault, and each daemon's log says that most ticks kept
    their plan, how late the neighbours' data is, and what would let the fleet move."""
    from agentd.runtime.daemon import kept_hint
    from fleetlib import LocalFleet

    assert kept_hint(10, 100, [2, 3], 0.05) == ""  # kept now and then: no hint
    assert "90 of the last 100 ticks" in kept_hint(90, 100, [2, 3], 0.05)
    name, base = MISSIONS["swap-planes"]
    fleet = LocalFleet(tmp_path, MISSION_DIR / name, mission_set=base + ("faults.delay_s=0.12", "faults.jitter_s=0.02"),
                       record=False)
    try:
        fleet.start()
        fleet.fly()
        time.sleep(8.0)  # the first report of kept ticks comes at once, the next 5 s later with the hint
        fleet.assert_running()
        snap = fleet.watch.snapshot()
    finally:
        fleet.close()
    assert not snap["formation_reached"]
    logs = {a: p.text() for a, p in fleet.daemons.items()}
    hinted = [a for a, t in logs.items() if "ticks kept their plan: the neighbours' data comes" in t]
    assert len(hinted) >= 3, {a: t[-1500:] for a, t in logs.items()}
    line = next(ln for ln in logs[hinted[0]].splitlines() if "ticks kept their plan" in ln)
    assert "agentd retime" in line and "T = 50 ms" in line, line
