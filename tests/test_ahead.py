"""One tick ahead, one publication per tick (agentd/runtime/daemon.py; docs/safety.md, "Ticks that
miss their deadline"): a plan drawn while a neighbour's plan in force is unknown keeps
clear of everything that neighbour can fly, or keeps the plan in force; the start one
tick ahead; the bounded wait for a neighbour's data on a real Zenoh session; the keys'
bad input."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from agentd.bus import wire
from agentd.bus.fleet import FleetBus
from agentd.control.mpc import AgentController
from agentd.control.prediction import lag_step
from agentd.control.settings import ControllerSettings, MpcSettings
from agentd.control.types import NeighborInfo, SolveStatus
from agentd.tools.launch import free_port
from agentd.config.machine_settings import DaemonSettings, InvalidSettings, ZenohSettings
from agentd.bus.transport import open_session


def _flown_with_a_plan(ctl: AgentController, x: np.ndarray, nbr: NeighborInfo, ticks: int) -> np.ndarray:
    """Fly ``ticks`` ticks against a known, still neighbour: the agent has a plan in force."""
    for k in range(ticks):
        res = ctl.step(k, x, [nbr])
        x = x + ctl.T * res.command_m_s
    return x


def _box_paths(rng, start: np.ndarray, plan: np.ndarray, age: int, Hp: int, T: float, lo: float, hi: float, n: int) -> np.ndarray:
    """(n, Hp, 2): where a neighbour can be at steps 1..Hp of the plan being made, if its
    last plan heard (``plan`` from ``start``) was published ``age`` ticks before: it flew
    that plan's first input, then any inputs in the box. Bang-bang and random ones."""
    first = start[:2] + T * plan[0, :2]  # at the tick after its plan's
    steps = age - 1 + Hp  # inputs after that, up to the last step of the plan being made
    out = []
    for j in range(n):
        if j < 8:  # straight at full speed in one of 8 directions
            a = 2 * np.pi * j / 8
            u = np.clip(np.array([np.cos(a), np.sin(a)]) * hi * 1.5, lo, hi)
            U = np.repeat(u[None, :], steps, axis=0)
        else:
            U = rng.uniform(lo, hi, (steps, 2))
        path = first[None, :] + T * np.cumsum(U, axis=0)  # positions after each input
        out.append(path[age - 1 :])  # steps 1..Hp of the plan being made (grid times m+1 .. m+Hp)
    return np.stack(out)


@pytest.mark.parametrize("seed", range(6))
def test_a_plan_drawn_with_an_unknown_neighbour_keeps_clear_of_all_it_can_fly(seed):
    """Random pairs: the neighbour's last plan heard is ``age`` ticks old (a lost or late
    message). Either the controller keeps its plan in force (status kept, exactly the
    shifted plan), or its new plan keeps 2 w from every path the neighbour can fly since."""
    rng = np.random.default_rng(seed)
    s = MpcSettings()
    c = s.controller
    lo, hi = float(max(c.u_min[:2])), float(min(c.u_max[:2]))
    kept = made = 0
    for trial in range(8):
        ctl = AgentController(s, "a", np.array([2.0, 0.0, 0.0]), 1)
        far = NeighborInfo("b", np.array([50.0, 50.0, 1.0]), np.zeros(3), np.zeros((c.Hu, 3)), 1, True)
        x = _flown_with_a_plan(ctl, np.array([0.0, 0.0, 1.0]), far, 3)
        ang = rng.uniform(0, 2 * np.pi)
        dist = rng.uniform(0.8, 8.0)
        age = int(rng.integers(2, 5))
        pos = x + np.array([dist * np.cos(ang), dist * np.sin(ang), 0.0])
        plan = np.zeros((c.Hu, 3))
        plan[:, :2] = rng.uniform(lo, hi, (c.Hu, 2)) * np.linspace(1, 0, c.Hu)[:, None]  # ends at rest
        nb = NeighborInfo("b", pos, np.zeros(3), plan, age, True, known=False)
        shifted = np.vstack([ctl._prev_plan[1:], ctl._prev_plan[-1:]])
        res = ctl.step(3, x, [nb])
        if res.status is SolveStatus.KEPT:
            kept += 1
            assert np.allclose(res.plan_u_m_s, shifted), "a kept plan is the plan in force, shifted"
            assert "b" in res.solver_status
            continue
        assert res.status in (SolveStatus.SOLVED, SolveStatus.SOLVED_INACCURATE), res.solver_status
        made += 1
        paths = _box_paths(rng, pos, plan, age, ctl.Hp, ctl.T, lo, hi, 120)  # (n, Hp, 2)
        gap = np.linalg.norm(paths - res.predicted_m[None, :, :2], axis=2)
        assert gap.min() >= s.avoidance.D, (trial, gap.min(), dist, age)
    assert kept + made == 8 and made > 0, (kept, made)  # both ways taken


def test_an_unknown_neighbour_close_by_keeps_the_plan_in_force_and_a_known_one_does_not():
    s = MpcSettings()
    ctl = AgentController(s, "a", np.zeros(3), 1)
    x = np.array([0.0, 0.0, 1.0])
    Hu = s.controller.Hu
    near = np.array([0.8, 0.0, 1.0])
    known = NeighborInfo("b", near, np.zeros(3), np.zeros((Hu, 3)), 1, True)
    x = _flown_with_a_plan(ctl, x, known, 2)
    assert ctl.step(2, x, [known]).status is SolveStatus.SOLVED
    unknown = NeighborInfo("b", near, np.zeros(3), np.zeros((Hu, 3)), 3, True, known=False)
    res = ctl.step(3, x, [unknown])
    assert res.status is SolveStatus.KEPT and not res.fallback
    # a neighbour whose last plan heard is far enough away that nothing it can fly comes near
    remote = NeighborInfo("b", np.array([30.0, 0.0, 1.0]), np.zeros(3), np.zeros((Hu, 3)), 3, True, known=False)
    assert ctl.step(4, x, [remote]).status is SolveStatus.SOLVED
    # the status is a wire value: a kept plan goes out on the bus as such
    assert "kept" in wire.PLAN_STATUSES


def test_the_start_one_tick_ahead_is_where_the_model_puts_the_vehicle():
    T = 0.1
    ctl = AgentController(MpcSettings(controller=ControllerSettings(T=T)), "a", np.zeros(3), 0)
    x, v = ctl.advance(7, [1.0, 2.0, 1.0], [0.3, 0.0, 0.0], [0.5, -0.5, 0.0])
    # the kinematic point (no lag learned yet): exactly x + T u, at the velocity u
    assert np.allclose(x, [1.05, 1.95, 1.0]) and (v is None or np.allclose(v, [0.5, -0.5, 0.0]))
    tau = 0.4
    lag = AgentController(MpcSettings(controller=ControllerSettings(T=T, velocity_tau_s=tau, identify_velocity_lag=False)),
                          "a", np.zeros(3), 0)
    A, B, C, D = lag_step(T, 0.0, tau)
    v0, u = np.array([0.3, 0.0, 0.0]), np.array([0.5, -0.5, 0.0])
    x1, v1 = lag.advance(7, [1.0, 2.0, 1.0], v0, u)
    s0 = np.stack([v0, v0])  # no step yet: the filtered command starts at the velocity
    assert np.allclose(x1, np.array([1.0, 2.0, 1.0]) + C @ s0 + D * u)
    assert np.allclose(v1, (A @ s0 + np.outer(B, u))[0])
    assert np.all(np.abs(x1[:2] - [1.0, 2.0]) < 0.1 * 0.5 + 1e-9)  # no farther than the faster of v and u


def test_the_wait_for_a_neighbours_data_is_bounded_and_ends_when_it_comes():
    ep = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(ZenohSettings(listen=(ep,)))
    peer = open_session(ZenohSettings(connect=(ep,)))  # the bus hears other sessions only
    try:
        with FleetBus(session, "f", "a1", ["a1", "a2"]) as bus, FleetBus(peer, "f", "a2", ["a1", "a2"]) as other:
            t0 = time.time()
            assert not bus.wait_for(["a2"], 5, t0 + 0.2)  # nothing comes: back at the bound
            assert 0.19 <= time.time() - t0 < 1.0

            def publish(tick: int, delay_s: float) -> None:
                time.sleep(delay_s)
                now = time.time()
                other.publish(wire.StateMsg(sender="a2", seq=tick, tick=tick, stamp_s=now, position_m=np.zeros(3),
                                            velocity_m_s=np.zeros(3), offset_m=np.zeros(3), mode="flying", controlled=True,
                                            plan_u_m_s=np.zeros((3, 3)), predicted_m=np.zeros((3, 3)), status="kept"))

            th = threading.Thread(target=publish, args=(6, 0.15))
            th.start()
            t0 = time.time()
            assert bus.wait_for(["a2"], 6, t0 + 3.0)  # the state of tick 6, with its plan, came
            took = time.time() - t0
            th.join()
            assert 0.1 <= took < 1.5, took
            st, pl = bus.snapshot()["a2"].pair(7)
            assert st.tick == pl.tick == 6 and pl.status == "kept"
            assert bus.wait_for(["a2"], 5, time.time())  # older data is had at once
    finally:
        peer.close()
        session.close()


@pytest.mark.parametrize("wait,lead", [(0.6, 0.5), (-0.1, 0.2), (0.2, float("nan"))])
def test_the_wait_and_the_publication_lead_must_leave_time_to_plan(wait, lead):
    with pytest.raises(InvalidSettings) as e:
        DaemonSettings(neighbor_wait=wait, publish_lead=lead)
    assert "daemon.neighbor_wait" in str(e.value) or "daemon.publish_lead" in str(e.value)


def test_the_bus_judges_what_came_when_it_is_read_and_a_full_inbox_is_judged_by_the_callback():
    """FleetBus's callbacks only keep what came (with its arrival time); reading the bus (a
    snapshot, a wait, its drops or links) decodes and judges it, in order. Real Zenoh
    sessions on loopback: valid states are kept with their plans, a broken payload and a
    stranger's state are counted once each, and a bus nobody reads never holds more than
    its inbox's bound undecoded (the callback judges them itself)."""
    from agentd.bus import fleet as fleet_mod

    ep = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(ZenohSettings(listen=(ep,)))
    peer = open_session(ZenohSettings(connect=(ep,)))
    try:
        with FleetBus(session, "f", "a1", ["a1", "a2"]) as bus, FleetBus(peer, "f", "a2", ["a1", "a2"]) as other:
            time.sleep(0.5)  # the subscriptions have reached the other session

            def state(tick: int) -> wire.StateMsg:
                return wire.StateMsg(sender="a2", seq=tick, tick=tick, stamp_s=time.time(), position_m=[float(tick), 0.0, 1.0],
                                     velocity_m_s=np.zeros(3), offset_m=np.zeros(3), mode="flying", controlled=True,
                                     plan_u_m_s=np.full((2, 3), 0.1 * tick), predicted_m=np.zeros((3, 3)), status="solved")

            t_sent = time.time()
            other.publish(state(1))
            peer.put(wire.state_key("f", "a2"), b"\xc1 not msgpack")
            peer.put(wire.state_key("f", "zz"), wire.encode(state(2)))
            other.publish(state(2))
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and len(bus._inbox) < 4:
                time.sleep(0.01)
            assert len(bus._inbox) == 4, "the callback kept what came, undecoded"
            heard = bus.snapshot()["a2"]
            assert not bus._inbox and [m.tick for m in heard.states] == [1, 2]
            st, pl = heard.pair()
            assert st.tick == pl.tick == 2 and np.allclose(pl.plan_u_m_s, 0.2)
            assert heard.state_rx_s >= t_sent  # its arrival, not when it was read
            by = bus.drops.snapshot()["by_reason"]
            assert by == {"not_msgpack": 1, "unknown_sender": 1}, by

            bound = fleet_mod._INBOX_PER_PEER * 1  # one peer
            most = 0
            for k in range(3, 3 + 5 * bound):  # nobody reads the bus meanwhile
                other.publish(state(k))
                most = max(most, len(bus._inbox))
                time.sleep(0.001)
            t_end = time.monotonic() + 0.5
            while time.monotonic() < t_end:
                most = max(most, len(bus._inbox))
                time.sleep(0.001)
            assert 0 < most <= bound
            assert bus.links()["a2"][0] == 2 + 5 * bound, bus.links()  # none lost, all judged
    finally:
        peer.close()
        session.close()
