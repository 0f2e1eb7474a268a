"""Neighbour slots (docs/safety.md, "Neighbour slots"): the packing bound, the trust region
that lets K slots hold every neighbour in reach, the refusal of too few slots, and dense
fleets flown with fewer slots than neighbours without a pair closer than D."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agentd.control.geometry import packing_bound, packing_radius
from agentd.control.mpc import AgentController, slot_plan
from agentd.control.qp import OsqpQp
from agentd.control.settings import AvoidanceSettings, ControllerSettings, MpcSettings, SolverSettings
from agentd.control.types import NeighborInfo
from agentd.config.mission import MissionError, load_mission
from sim.batch.trial import run_trial


def _greedy_packing(rng: np.random.Generator, radius: float, spacing: float, tries: int) -> int:
    """Points dropped at random within ``radius`` of the origin (an agent there too), kept
    when at least ``spacing`` from all kept ones: a packing, not the densest."""
    kept = [np.zeros(2)]
    for _ in range(tries):
        r = radius * math.sqrt(rng.uniform())
        a = rng.uniform(0, 2 * math.pi)
        p = np.array([r * math.cos(a), r * math.sin(a)])
        if all(np.linalg.norm(p - q) >= spacing for q in kept):
            kept.append(p)
    return len(kept) - 1


@pytest.mark.parametrize("radius", [0.49, 0.5, 0.62, 0.75, 0.9, 1.2, 2.0])
def test_packing_bound_holds_random_packings(radius):
    rng = np.random.default_rng(int(radius * 100))
    most = max(_greedy_packing(rng, radius, 0.5, 3000) for _ in range(6))
    assert most <= packing_bound(radius, 0.5), (most, packing_bound(radius, 0.5))


def test_packing_bound_known_values():
    assert packing_bound(0.49, 0.5) == 0  # nobody fits closer than the spacing
    assert 6 <= packing_bound(0.5, 0.5) <= 7  # the hexagon's six touch at exactly the spacing
    # the hexagonal lattice's first two rings lie within 2 spacings (6 at s, 6 at sqrt(3) s, 6 at 2 s)
    assert packing_bound(1.0, 0.5) >= 18
    for k in (8, 10, 14, 30):  # the inverse: the largest radius whose bound fits k
        r = packing_radius(k, 0.5, 10.0)
        assert packing_bound(r, 0.5) <= k < packing_bound(r * 1.02 + 1e-6, 0.5)


def test_too_few_slots_are_refused_naming_the_number_needed():
    s = MpcSettings(avoidance=AvoidanceSettings(neighbor_slots=5))
    with pytest.raises(Exception) as e:
        AgentController(s, "a", np.zeros(3), 20)
    assert "avoidance.neighbor_slots" in str(e.value) and "at least 8 are needed" in str(e.value)
    # as many slots as neighbours: no trust region; more neighbours than the bound needs: none either
    assert slot_plan(s, 5) == (5, math.inf)
    K, rho = slot_plan(MpcSettings(avoidance=AvoidanceSettings(neighbor_slots=10)), 29)
    assert K == 10 and 0.0 < rho < 0.1


def test_a_mission_with_too_few_slots_fails_before_flight_naming_the_file(tmp_path):
    lines = ['[mission]\nname = "few"\n', "[controller]\nT = 0.1\nHp = 15\nHu = 10\n", "[avoidance]\nneighbor_slots = 4\n"]
    for i in range(12):
        x, y = 1.5 * (i % 4), 1.5 * (i // 4)
        lines.append(f'[[agents]]\nid = "a{i}"\nstart = [{x}, {y}, 1.0]\noffset = [{x}, {y}, 0.0]\n')
    path = tmp_path / "few.toml"
    path.write_text("\n".join(lines))
    with pytest.raises(MissionError) as e:
        load_mission(path)
    text = str(e.value)
    assert str(path) in text and "avoidance.neighbor_slots" in text and "at least 8" in text and "12 agents" in text


def test_each_step_fills_its_slots_nearest_first_and_the_trust_region_holds():
    """A crowd of 14 around the agent, 8 slots: at every step the slots hold the 8 nearest
    in reach, and the plan stays within rho of the shifted plan at every step."""
    s = MpcSettings(avoidance=AvoidanceSettings(neighbor_slots=8))
    ctl = AgentController(s, "m", np.zeros(3), 14)
    K, rho = slot_plan(s, 14)
    rng = np.random.default_rng(3)
    pts = []
    while len(pts) < 14:  # a crowd at least 0.65 m apart and from the agent, within 2 m
        p = rng.uniform(-2, 2, 2)
        if np.linalg.norm(p) >= 0.65 and all(np.linalg.norm(p - q) >= 0.65 for q in pts):
            pts.append(p)
    nbrs = [NeighborInfo(f"n{j:02d}", np.r_[p, 1.0], np.zeros(3), np.zeros((10, 3)), 1, True) for j, p in enumerate(pts)]
    x = np.array([0.0, 0.0, 1.0])
    prev = None
    for k in range(6):
        res = ctl.step(k, x, nbrs)
        used = ctl._slot_nbr  # (K, Hp) neighbour per slot and step, -1 none
        assert used.shape == (K, ctl.Hp)
        for t in range(ctl.Hp):
            ids = [i for i in used[:, t] if i >= 0]
            assert len(ids) == len(set(ids)) <= K
            d = np.linalg.norm(np.array(pts) - x[:2], axis=1)  # neighbours hold still: their plans are zero
            if ids:  # nearest first: no unslotted neighbour is nearer than a slotted one
                assert d[ids].max() <= np.sort(d)[len(ids) - 1] + 1e-9
        if prev is not None:  # the plan moved at most rho per axis from the shifted previous plan
            shifted = np.vstack([prev[1:], prev[-1:]])
            moved = np.abs(ctl.M @ (res.plan_u_m_s - shifted))[:, :2]
            assert moved.max() <= rho + 1e-6, (moved.max(), rho)
        prev = res.plan_u_m_s
        x = x + 0.1 * res.command_m_s
        nbrs = [NeighborInfo(nb.id, nb.position_m, nb.offset_m, nb.plan_u_m_s, 1, True) for nb in nbrs]


def _crowd_mission(n: int, seed: int, slots: int) -> str:
    """n agents on a jittered grid 0.9 m apart swapping to the mirrored grid: dense, many
    neighbours in reach at once."""
    rng = np.random.default_rng(seed)
    side = int(math.ceil(math.sqrt(n)))
    starts = np.array([[0.9 * (i % side), 0.9 * (i // side)] for i in range(n)]) + rng.uniform(-0.1, 0.1, (n, 2))
    goals = starts[::-1].copy()
    offsets = goals - goals.mean(axis=0)
    lines = ['[mission]\nname = "crowd"\n', "[controller]\nT = 0.1\nHp = 15\nHu = 10\n",
             f"[avoidance]\nneighbor_slots = {slots}\n", "[sim]\nmax_steps = 1\n"]
    for i, (s, d) in enumerate(zip(starts, offsets)):
        lines.append(f'[[agents]]\nid = "a{i:02d}"\nstart = [{s[0]:.4f}, {s[1]:.4f}, 1.0]\noffset = [{d[0]:.4f}, {d[1]:.4f}, 0.0]\n')
    return "\n".join(lines)


@pytest.mark.parametrize("seed", range(2))
def test_a_dense_fleet_with_fewer_slots_than_neighbours_keeps_D(tmp_path, seed):
    path = tmp_path / f"crowd-{seed}.toml"
    path.write_text(_crowd_mission(12, seed, 8))
    m = load_mission(path, overrides=["sim.max_steps=120"])
    r = run_trial(m, seed=seed, settle_steps=0)
    D = m.mpc.avoidance.D
    assert r.min_pair_distance_continuous_m() >= D, f"closest pair {r.min_pair_distance_continuous_m():.4f} m < D"
    assert r.fallbacks.sum() == 0
    assert r.formation_error_m[-1] < r.formation_error_m[0]  # and it gets on with the swap


def test_after_skipped_ticks_the_plan_in_force_is_shifted_by_the_ticks_that_passed():
    """A daemon that skipped grid times flew its published plan's inputs for them (the
    watchdog): the controller's shifted plan, its warm start and its fallback, starts
    where that plan has got to, not one step on."""
    s = MpcSettings(avoidance=AvoidanceSettings(D=0.5))
    ctl = AgentController(s, "a", np.zeros(3), 1)
    far = NeighborInfo("b", np.array([5.0, 5.0, 1.0]), np.array([2.0, 0.0, 0.0]), None, 1, True)
    x = np.array([0.0, 0.0, 1.0])
    first = ctl.step(0, x, [far])
    plan = first.plan_u_m_s  # the kinematic point: the published plan is the inputs
    assert np.abs(plan).max() > 0.1  # it moves towards its slot
    # three ticks later (1 and 2 were flown on the plan): the fallback flies plan[3:]
    # a real solver that cannot solve: OSQP cut at one iteration, no iterate accepted
    ctl._qp = OsqpQp(ctl._P_pattern, ctl._A_pattern, SolverSettings(backend="osqp", max_iter=1, check_termination=1, accept_residual=0.0))
    x3 = x + 0.1 * plan[:3].sum(axis=0)
    res = ctl.step(3, x3, [far])
    assert res.fallback and "published plan" in res.solver_status
    expected = np.vstack([plan[3:], np.repeat(plan[-1:], 3, axis=0)])
    np.testing.assert_allclose(res.plan_u_m_s, expected)
