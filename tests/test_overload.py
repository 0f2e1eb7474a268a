"""Overload stays safe (issue 14, item 5): a grid time whose tick cannot command the vehicle
in time flies the published plan's input for it (agentd/runtime/daemon.py, module docstring).

Two fast tests of the daemon in this process, on the real kinematic plant driver and a real
Zenoh session on 127.0.0.1 (a free port): the bookkeeping grid time by grid time on a
settable clock, and the loop with ticks that really overrun (their driver read burns the
CPU for longer than T). Then a fleet of real processes under twice the CPU it can serve:
`agentd launch` flies a 4-agent swap while its four daemons are confined to one core that
a CPU hog also burns; the recording's truth streams say no pair came closer than D.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from agentd.bus import wire
from agentd.bus.fleet import FleetBus
from agentd.runtime.daemon import REST_M_S, Daemon
from agentd.tools.launch import free_port
from agentd.config.machine_settings import DaemonSettings, MachineConfig, ZenohSettings
from drivers.kinematic import KinematicDriverSettings
from agentd.config.mission import load_mission
from agentd.bus.transport import open_session
from drivers.base import VehicleState
from drivers.kinematic import KinematicDriver
from fleetlib import MISSIONS, ROOT, agentd_argv, set_args
from sim.batch.table41 import FORMULATIONS


#: the default formulation (the separating planes, none of the mission's tuning) on the
#: mission's own clock, T = 0.01 s: 274 ticks to the formation in the batch simulator
DEFAULT_PLANES = tuple(FORMULATIONS["planes"])


class Clock:
    """A settable wall clock, shared by the daemon and its plant."""

    def __init__(self, t: float):
        self.t = t

    def __call__(self) -> float:
        return self.t


def _config(mission) -> tuple[MachineConfig, ZenohSettings]:
    z = ZenohSettings(listen=(f"tcp/127.0.0.1:{free_port()}",))
    return MachineConfig(agent_id="a1", mission=mission, zenoh=z, daemon=DaemonSettings(start="now")), z


# --------------------------------------------------------------------------- the bookkeeping


def test_every_grid_time_gets_one_command_from_the_plan_the_neighbours_know(caplog):
    mission = load_mission(MISSIONS / "formation-4-post.toml", ["controller.T=0.05", *DEFAULT_PLANES])
    T, Hu = mission.mpc.controller.T, mission.mpc.controller.Hu
    k = 40_000  # a grid tick; its grid time k T is 2000 s on the settable clock
    clk = Clock((k - 1) * T + 0.001)
    cfg, z = _config(mission)
    driver = KinematicDriver(KinematicDriverSettings(command_timeout_s=0.0), mission.agents[0].start_m, clock=clk)
    session = open_session(z)
    caplog.set_level(logging.WARNING, logger="agentd.daemon")
    heard: dict[str, list] = {"state": [], "plan": []}

    def _heard(s) -> None:  # a state and the plan it carries
        m = wire.decode(s.payload.to_bytes(), "state", "a1")
        heard["state"].append(m)
        heard["plan"].append(m.plan)

    subs = [session.declare_subscriber(wire.state_key(mission.fleet, "a1"), _heard)]
    try:
        with FleetBus(session, mission.fleet, "a1", mission.ids) as bus:
            driver.start()
            d = Daemon(cfg, driver, bus, clock=clk)
            start = driver.state().position_m.copy()
            at = start.copy()

            def flies(u, dt_s: float) -> None:
                """The plant moves on ``u`` for the next ``dt_s`` (the real driver integrates it)."""
                nonlocal at
                clk.t += dt_s
                now = driver.state().position_m
                assert np.allclose(now - at, np.asarray(u) * dt_s, atol=1e-12), (now - at, u)
                at = now.copy()

            def goto(t_s: float) -> None:  # the clock to t_s, the plant flying its command meanwhile
                nonlocal at
                clk.t = t_s
                at = driver.state().position_m.copy()

            def loop_top(g: int) -> bool:  # what the loop does first at grid time g
                with d._cmd_lock:
                    return d._fly_plan_locked(g)

            def kept_of(tick: int):
                deadline = time.monotonic() + 2.0
                while time.monotonic() < deadline:
                    got = [m for m in heard["plan"] if m.tick == tick]
                    st = [m for m in heard["state"] if m.tick == tick]
                    if got and st:
                        return st[-1], got[-1]
                    time.sleep(0.01)
                raise AssertionError(f"nothing published for tick {tick}: {[m.tick for m in heard['plan']]}")

            plan = np.zeros((Hu, 3))
            plan[:, 0] = 0.1 * np.arange(1, Hu + 1)
            plan[-1] = [0.0, 0.3, 0.0]  # ends moving: not at rest
            # the tick made during grid time k - 1 puts its plan in force for grid time k; nothing is sent yet
            d._busy_tick = k - 1
            assert d._command_tick(k, plan, start)
            assert not driver.state().velocity_m_s.any()
            # grid time k: the loop sends the plan's own first input, no plan step
            goto(k * T)
            d._busy_tick = None
            assert loop_top(k) and d.stats.plan_steps == 0
            d._busy_tick = k  # the loop now makes the plan for k + 1
            flies(plan[0], 0.02)
            # grid time k+1 comes while the loop is still on it: the watchdog flies plan[1], once,
            # and publishes the plan in force as the plan of tick k+1 (kept)
            goto((k + 1) * T)
            assert d.on_grid(k + 1) and d.stats.plan_steps == 1
            assert not d.on_grid(k + 1)  # one command per grid time
            st, pl = kept_of(k + 1)
            assert pl.status == "kept" and np.allclose(pl.plan_u_m_s[0], plan[1]) and len(pl.plan_u_m_s) == Hu
            assert np.allclose(st.position_m, start + T * plan[0])  # where the plan puts the vehicle at k+1
            assert d.stats.kept_published == 1
            flies(plan[1], 0.03)
            # the answer for k+1 comes after its grid time: neither flown nor in force, nor published
            assert not d._command_tick(k + 1, -plan, start)
            assert d.stats.late_results == 1 and d.stats.plan_steps == 1
            flies(plan[1], 0.02)  # the late answer did not replace the grid time's plan input
            # the loop, late, starts at grid time k+2: step 2 of the plan of tick k, kept again
            goto((k + 2) * T)
            assert loop_top(k + 2)
            flies(plan[2], 0.01)
            assert kept_of(k + 2)[1].status == "kept" and d.stats.kept_published == 2
            # the loop idle (between ticks): the watchdog leaves the grid time to the loop
            d._busy_tick = None
            assert not d.on_grid(k + 3)
            # past the end of a plan that ends moving: brake to zero, and say so once
            d._busy_tick = k + 2
            goto((k + Hu) * T)
            assert d.on_grid(k + Hu)
            flies(np.zeros(3), 0.01)
            assert d.stats.plan_brakes == 1
            braked = [r.getMessage() for r in caplog.records if "braking to zero" in r.getMessage()]
            assert len(braked) == 1 and f"plan of tick {k} ran out" in braked[0], braked
            # past the end of a plan that ends at rest: its last input is held, no brake counted
            rest = plan.copy()
            rest[-1] = [REST_M_S / 2, 0.0, 0.0]
            goto((k + 19) * T + 0.001)
            assert d._command_tick(k + 20, rest, start)
            goto((k + 20 + Hu + 3) * T)
            assert d.on_grid(k + 20 + Hu + 3)
            flies(rest[-1], 0.01)
            assert d.stats.plan_brakes == 1 and d.stats.plan_steps == 4
            # a withheld state publishes nothing, not even the plan kept
            d._withheld = True
            n_kept = d.stats.kept_published
            goto((k + 41) * T)
            assert d.on_grid(k + 41)
            assert d.stats.kept_published == n_kept
            flies(rest[-1], 0.01)
            # hold (and land) clear the plan in force: nothing is flown over them
            d._safe_hold()
            goto((k + 42) * T)
            assert not d.on_grid(k + 42)
            assert d.summary()["plan_steps"] == 5 and d.summary()["plan_brakes"] == 1
            driver.close()
    finally:
        for sub in subs:
            sub.undeclare()
        session.close()


def test_in_the_thesis_formulation_a_grid_time_without_a_plan_brakes_and_says_so():
    """The thesis's formulations have no argument for flying a plan on open loop: the
    watchdog brakes instead, and the kept message is the vehicle at rest where the plan put it."""
    mission = load_mission(MISSIONS / "formation-4-post.toml", ["controller.T=0.05"])
    assert not mission.mpc.avoidance.planes
    T, Hu = mission.mpc.controller.T, mission.mpc.controller.Hu
    k = 40_000
    clk = Clock((k - 1) * T + 0.001)
    cfg, z = _config(mission)
    driver = KinematicDriver(KinematicDriverSettings(command_timeout_s=0.0), mission.agents[0].start_m, clock=clk)
    session = open_session(z)
    heard: list = []
    sub = session.declare_subscriber(wire.state_key(mission.fleet, "a1"),
                                     lambda s: heard.append(wire.decode(s.payload.to_bytes(), "state", "a1").plan))
    try:
        with FleetBus(session, mission.fleet, "a1", mission.ids) as bus:
            driver.start()
            d = Daemon(cfg, driver, bus, clock=clk)
            start = driver.state().position_m.copy()
            plan = np.zeros((Hu, 3))
            plan[:, 0] = 0.4
            d._busy_tick = k - 1
            assert d._command_tick(k, plan, start)
            clk.t = k * T
            with d._cmd_lock:
                assert d._fly_plan_locked(k)  # its own first input
            d._busy_tick = k  # the loop is late with the plan for k + 1
            clk.t = (k + 1) * T - 0.25 * T  # the publication deadline of tick k + 1
            assert d.on_deadline(k + 1)
            at = driver.state().position_m.copy()
            clk.t = (k + 1) * T
            assert d.on_grid(k + 1) and d._commanded_tick == k + 1  # the watchdog brakes grid time k + 1
            clk.t += 0.02
            assert np.allclose(driver.state().position_m, at + 0.25 * T * plan[0], atol=1e-9)  # then stands
            assert d.stats.plan_brakes == 1 and d.stats.kept_published == 1 and d.stats.plan_steps == 0
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline and not any(m.tick == k + 1 for m in heard):
                time.sleep(0.01)
            kept = [m for m in heard if m.tick == k + 1]
            assert kept and kept[0].status == "kept" and not np.asarray(kept[0].plan_u_m_s).any()
            assert np.allclose(kept[0].predicted_m[:, 0], start[0] + T * 0.4)  # at rest where the plan put it
            driver.close()
    finally:
        sub.undeclare()
        session.close()


# --------------------------------------------------------------------------- the loop, overrunning


class BurningDriver(KinematicDriver):
    """The kinematic plant, whose state() burns the CPU for ``burn_s`` on every ``every``-th
    call (a tick that really overruns), and which keeps every velocity command it gets as
    (wall time, velocity)."""

    name = "burning"

    def __init__(self, *a, burn_s: float, every: int, **kw):
        super().__init__(*a, **kw)
        self.burn_s, self.every, self.calls = burn_s, every, 0
        self.sent: list[tuple[float, np.ndarray]] = []
        self._sent_lock = threading.Lock()

    def state(self) -> VehicleState:
        self.calls += 1
        if self.calls % self.every == 0:
            end = time.perf_counter() + self.burn_s
            while time.perf_counter() < end:
                pass
        return super().state()

    def send_velocity(self, velocity_world_m_s, yaw_rate_rad_s: float = 0.0) -> None:
        with self._sent_lock:
            self.sent.append((time.time(), np.array(velocity_world_m_s, float)))
        super().send_velocity(velocity_world_m_s, yaw_rate_rad_s)


def test_overrunning_ticks_fly_the_published_plan_one_command_per_grid_time():
    mission = load_mission(MISSIONS / "formation-4-post.toml", ["controller.T=0.05", *DEFAULT_PLANES])
    T = mission.mpc.controller.T
    cfg, z = _config(mission)
    driver = BurningDriver(KinematicDriverSettings(), mission.agents[0].start_m, burn_s=1.6 * T, every=3)
    session = open_session(z)
    plans: list[wire.PlanMsg] = []
    try:
        sub = session.declare_subscriber(wire.state_key(mission.fleet, "a1"),
                                         lambda s: plans.append(wire.decode(s.payload.to_bytes(), "state", "a1").plan))
        with FleetBus(session, mission.fleet, "a1", mission.ids) as bus:
            driver.start()
            daemon = Daemon(cfg, driver, bus)
            stats = daemon.run(threading.Event(), max_ticks=24)
            driver.close()
        time.sleep(0.2)  # the last plans reach the subscriber
        sub.undeclare()
    finally:
        session.close()
    stalls = 24 // 3
    # every stalled tick overran its grid time: the next grid time flew the plan
    assert stats.deadline_misses >= stalls and stats.plan_steps >= stalls, stats.summary()
    assert stats.late_results >= stalls  # each stalled tick's answer came after its grid time: not flown
    # one command per grid time, in grid order: never an older grid time's answer after a newer one
    grid = [int(np.floor(t / T + 1e-4)) for t, _ in driver.sent]
    assert all(b > a for a, b in zip(grid, grid[1:])), grid
    assert len(driver.sent) == stats.ticks - stats.late_results + stats.plan_steps
    # every grid time commanded is published once: the plan made for it, or the plan in force kept
    by_tick = {p.tick: np.asarray(p.plan_u_m_s) for p in plans}
    made = {p.tick for p in plans if p.status != "kept"}
    assert len(plans) == len(by_tick)  # one publication per tick
    assert len(made) == stats.ticks - stats.late_results  # a late answer is neither flown nor published
    assert len(by_tick) - len(made) == stats.kept_published == stats.plan_steps
    # each command is the first input of the plan published for its grid time (made or kept):
    # what the vehicle flies is what the neighbours hold
    for (_t, u), g in zip(driver.sent, grid):
        assert g in by_tick and np.allclose(u, by_tick[g][0]), (g, u, sorted(by_tick))
    # and a kept plan is the plan in force, rolled on: its inputs are the older plan's
    for g in sorted(set(by_tick) - made):
        older = max(kp for kp in by_tick if kp < g)
        P = by_tick[older]
        assert np.allclose(by_tick[g][0], P[min(g - older, len(P) - 1)]), g


# --------------------------------------------------------------------------- a fleet under twice its CPU


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _procs_with(text: str) -> list[int]:
    """Pids of the processes whose command line holds ``text`` (Linux /proc)."""
    out = []
    for name in os.listdir("/proc"):
        if name.isdigit() and int(name) != os.getpid() and text in _cmdline(int(name)):
            out.append(int(name))
    return out


def _pin(pid: int, cpus: set[int]) -> None:
    """Every thread of ``pid`` onto ``cpus`` (threads it starts later inherit it)."""
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return
    for tid in tids:
        try:
            os.sched_setaffinity(tid, cpus)
        except OSError:  # the thread ended meanwhile
            pass


SWAP = MISSIONS / "swap-square-4.toml"
FLIGHT_S = 12.0


def _fly_on_one_busy_core(tmp_path, hogs: int):
    """Launch the square swap with its four daemons pinned to one core that ``hogs`` CPU hogs
    burn too; everything else of the fleet keeps the other cores. Returns the launcher's
    summary, the recording's path and the pids seen running."""
    cpus = sorted(os.sched_getaffinity(0))
    core = {cpus[-1]}
    rest = set(cpus[:-1]) or core
    work = tmp_path / f"work-{hogs}"
    rec = tmp_path / f"fleet-{hogs}.mcap"
    sets = set_args(DEFAULT_PLANES)
    argv = agentd_argv("launch", str(SWAP), *sets, "--duration", str(FLIGHT_S), "--timeout", "60",
                       "--workdir", str(work), "--record", str(rec))
    burners: list[subprocess.Popen] = []
    launch = None
    seen_running: set[int] = set()
    try:
        for _ in range(hogs):
            burners.append(subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True,
                                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                            stderr=subprocess.DEVNULL))
            os.sched_setaffinity(burners[-1].pid, core)
        launch = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  stdin=subprocess.DEVNULL, start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        os.sched_setaffinity(launch.pid, rest)  # the launcher (and, inherited, the router, recorder and vehicles)
        deadline = time.monotonic() + 110
        while launch.poll() is None and time.monotonic() < deadline:
            for pid in _procs_with(str(work)):
                seen_running.add(pid)
                line = _cmdline(pid)
                _pin(pid, core if " run --config " in line else rest)
            time.sleep(0.2)
        out, err = launch.communicate(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        for p in (launch, *burners):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
    assert launch.returncode == 0, err[-4000:]
    # (d) every process of the fleet has exited: none is left with the work directory in its command line
    assert len(seen_running) >= 7, seen_running  # 4 daemons, the router, the recorder, the vehicle process
    assert _procs_with(str(work)) == []
    return json.loads(out), rec


def _plan_counts(recd) -> tuple[int, int]:
    """(kept, made): the plans a recording's daemons told again as kept and the ones they
    solved (solved or solved inaccurately), one per agent and tick."""
    kept = made = 0
    for t in recd.agents.values():
        status = dict(zip(t.plan_ticks, t.plan_status))
        kept += sum(1 for s in status.values() if s == "kept")
        made += sum(1 for s in status.values() if s in ("solved", "solved_inaccurate"))
    return kept, made


def _overloaded(live: dict) -> bool:
    """Deadlines were missed at one grid time in ten or more."""
    return live["deadline_misses"] >= 0.1 * 4 * FLIGHT_S / 0.01


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="CPU affinity and /proc: Linux")
def test_a_fleet_under_twice_the_cpu_it_can_serve_keeps_D(tmp_path):
    """Four daemons of the square swap at T = 0.01 s need about 1.3 cores (a third of a core
    each, measured unloaded on a 2-core machine); here they are confined to one core, which
    CPU hogs burn too. The router, the recorder, the vehicle process and the launcher keep
    the other cores. With one hog each daemon has about a fifth of a core, a tick takes about
    9 ms of wall time against the 10 ms period, and many plans are not ready by their
    deadline or are kept for a neighbour whose plan is unknown: the vehicles fly the plans
    in force, told again as kept (docs/safety.md, "Ticks that miss their deadline"). The
    true motion keeps D, and what each vehicle flew is what it published (measured: the
    fleet formed in 3 of 3 runs, closest pair 0.77-0.79 m; progress is not asserted, it
    depends on the machine).

    A faster machine serves the fleet on a fifth of a core (a CI machine missed 258 deadlines
    where this test needs 480): the flight is then flown again with four hogs, an eighth of a
    core each, so that the overload the test is about does happen. A core so starved that no
    daemon ever had its neighbours' messages of the tick before in time keeps every plan in
    force (safe, and nothing moves: seen once in a full suite, 4,021 plans kept, none made):
    the flight is then flown again with the four daemons alone on the core, a quarter of a
    core each, which still overloads them, so that plans are made and kept."""
    from agentd.agent.referee import StreamReferee
    from agentd.tools.replay import load_recording

    live, rec = _fly_on_one_busy_core(tmp_path, hogs=1)
    recd = load_recording(str(rec))
    if not _overloaded(live):
        live, rec = _fly_on_one_busy_core(tmp_path, hogs=4)
        recd = load_recording(str(rec))
    elif _plan_counts(recd)[1] == 0:
        live, rec = _fly_on_one_busy_core(tmp_path, hogs=0)
        recd = load_recording(str(rec))

    # (a) the daemons were overloaded: many deadlines missed, many grid times without a tick of their own
    grid_times = sum(a["ticks"] for a in live["per_agent"].values()) + live["plan_steps"]
    per = {a: (s["ticks"], s["deadline_misses"], s["plan_steps"], s.get("unknown_ticks"), s.get("late_results"))
           for a, s in live["per_agent"].items()}
    figures = {k: live.get(k) for k in ("deadline_misses", "plan_steps", "plan_brakes", "late_results",
                                        "starved_grid_times", "fallbacks",
                                        "plan_step_lag_max_ms_worst", "min_distance_continuous_m", "truth_judged_s",
                                        "cpu_percent_per_daemon", "formation_error_m")}
    expected = 4 * FLIGHT_S / 0.01
    assert grid_times >= 0.8 * expected, (grid_times, figures, per)
    assert _overloaded(live), (figures, per)
    # (b) and flew the plan they had published at one grid time in ten or more, the same bar
    # as for the misses (measured: about one in four here; one in six, 896 of 5160, on a CI
    # machine that missed 679 deadlines; how many depends on the machine, that they are
    # flown does not)
    assert live["plan_steps"] >= 0.1 * grid_times, (figures, per)
    assert all(s["plan_steps"] > 0 for s in live["per_agent"].values()), per

    # (c) no pair came closer than D on the vehicles' true motion, judged from the recording
    m = recd.mission
    D = m.mpc.avoidance.D
    starts = [c["t_s"] for c in recd.commands if c.get("command") == "start"]
    assert starts, "no start command in the recording"
    ref = StreamReferee(m.ids, D, m.mpc.obstacles, None, start_s=min(starts))
    flying = [t for a in recd.agents.values() for t, mode in zip(a.state_stamps_s, a.modes) if mode in ("flying", "hold", "fallback")]
    ref.end_s = max(flying)
    moved = {}
    for a in m.ids:
        t = recd.agents[a]
        p = np.asarray(t.truth_positions_m)
        moved[a] = float(np.linalg.norm(p[:, :2] - p[0, :2], axis=1).max())
        for stamp, pos in zip(t.truth_stamps_s, t.truth_positions_m):
            ref.add(a, stamp, pos)
    ref.advance()
    snap = ref.snapshot()
    assert snap["truth_judged_s"] >= 0.8 * FLIGHT_S, snap
    assert snap["violation_s_continuous"] == 0.0, (snap, figures)
    assert snap["min_distance_continuous_m"] >= D, (snap, figures)
    # (e) what each vehicle flew is what it published: tick m's start is tick m-1's start
    # moved on by that message's first input (made or kept), to within a command's lateness
    T = m.mpc.controller.T
    for a in m.ids:
        t = recd.agents[a]
        u0 = dict(zip(t.plan_ticks, t.plan_u0_m_s))
        ks, X = list(t.state_ticks), np.asarray(t.positions_m)
        errs = [float(np.linalg.norm(X[n, :2] - X[n - 1, :2] - T * np.asarray(u0[ks[n - 1]])[:2]))
                for n in range(1, len(ks)) if ks[n] == ks[n - 1] + 1 and ks[n - 1] in u0 and t.modes[n - 1] == "flying"]
        assert errs and float(np.median(errs)) < 1e-6 and max(errs) < 0.15, (a, np.percentile(errs, [50, 99, 100]))
    kept, made = _plan_counts(recd)
    # (f) plans were kept (the plan in force told again) and plans were made; how many of
    # each depends on how starved the core was (measured: 4,017 kept and 720 made with the
    # daemons alone on the core, 4,021 and none once in a full suite with one hog)
    assert kept > 0 and made > 0, (kept, made, moved)
    # the launcher's own referee (the live truth streams) agrees
    assert live["violation_s_continuous"] == 0.0 and live["violation_ticks"] == 0, figures
    print(json.dumps({"figures": figures, "per_agent": per, "recording": snap, "moved_m": moved}))
