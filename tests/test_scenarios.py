"""The shipped missions flown in the in-process simulator: formation, avoidance, anchors,
workspace bounds, and seeded noise. Real controllers, real OSQP solves, no mocks."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from agentd.config.mission import Mission, load_mission
from sim.batch.trial import run_trial
from sim.batch.result import TrialResult

ROOT = Path(__file__).resolve().parents[1]
MISSIONS_DIR = ROOT / "deploy" / "missions"
SWAPS = ["swap-square-2", "swap-square-3", "swap-square-4"]


@lru_cache(maxsize=None)
def mission(name: str, overrides: tuple[str, ...] = ()) -> Mission:
    return load_mission(MISSIONS_DIR / f"{name}.toml", list(overrides))


@lru_cache(maxsize=None)
def trial(name: str, seed: int, overrides: tuple[str, ...] = ()) -> TrialResult:
    return run_trial(mission(name, overrides), seed)


def figures(r: TrialResult) -> str:
    return (
        f"reached_step={r.reached_step} steps={r.steps} violation_steps={r.violation_steps()} "
        f"min_pair={r.min_pair_distance_m():.4f} min_obstacle={r.min_obstacle_clearance_m():.4f} "
        f"connectivity_violation_steps={r.connectivity_violation_steps()} fallbacks={int(r.fallbacks.sum())} "
        f"final_error={r.formation_error_m[-1]:.4f}"
    )


def spread_m(positions_m: np.ndarray, m: Mission) -> np.ndarray:
    """Largest pairwise distance of the virtual agents x_i - d_i, from the positions and the
    mission's own offsets (not the result's): (K, N, 3) -> (K,). Zero when the agents sit on
    their offsets up to a common translation."""
    z = positions_m - np.array([a.offset_m for a in m.agents])[None]
    return np.linalg.norm(z[:, :, None] - z[:, None], axis=-1).max(axis=(1, 2))


def assert_reached(r: TrialResult, m: Mission) -> None:
    """The formation was reached, at the step reported, no sooner than the input bounds allow,
    and held for the settle period flown after it."""
    tol = m.sim.formation_tolerance_m
    assert r.reached_step is not None, figures(r)
    k = r.reached_step
    assert 0 < k <= m.sim.max_steps, figures(r)
    spread = spread_m(r.positions_m, m)
    # the reported step is the first one at which the positions are in formation
    assert spread[k] <= tol + 1e-12 and (spread[:k] > tol).all(), (k, spread[max(0, k - 3) : k + 1], figures(r))
    # no sooner than the input bounds allow: each x_i moves at most T |u|max sqrt(3) per step,
    # so a pairwise distance of virtual agents shrinks at most twice that
    c = m.mpc.controller
    u_max = max(abs(u) for u in (*c.u_min, *c.u_max))
    fastest = (spread[0] - tol) / (2 * np.sqrt(3) * u_max * c.T)
    assert k >= fastest, (k, fastest, figures(r))
    # held: the settle period after the first arrival stays near the formation and ends in it
    if r.steps > k:
        assert spread[k:].max() <= 1.5 * tol, (spread[k:].max(), figures(r))
        assert spread[-1] <= tol, figures(r)


def segment_point_distance(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> float:
    """Distance (x, y) from point p to the segment a-b."""
    ab, ap = b - a, p - a
    t = np.clip(np.dot(ap, ab) / np.dot(ab, ab), 0.0, 1.0)
    return float(np.linalg.norm(ap - t * ab))


# --------------------------------------------------------------------------- formation around a post


@pytest.mark.parametrize("name", ["formation-4-post", "formation-4-post-connectivity"])
def test_formation_around_the_post(name):
    m = mission(name)
    r = trial(name, m.sim.seed)
    D = m.mpc.avoidance.D
    assert_reached(r, m)
    assert r.violation_steps() == 0, figures(r)  # no pair below D, nobody within D of the post
    assert r.min_pair_distance_m() >= D, figures(r)
    assert int(r.fallbacks.sum()) == 0, figures(r)
    if name.endswith("connectivity"):
        assert r.E_m == m.mpc.connectivity.E
        assert r.connectivity_violation_steps() == 0, figures(r)

    (post,) = m.mpc.obstacles
    clear = r.obstacle_clearances_m()[:, :, 0]  # (K+1, N)
    per_agent = clear.min(axis=0)
    assert (per_agent >= D).all(), f"clearance to the post per agent {per_agent} < D = {D}"
    # ... and that took going around: the straight line from each agent's start to where it
    # ended passes within D of the post, so every path had to bend.
    c = np.array(post.center_xy_m)
    for i, agent in enumerate(m.agents):
        straight = segment_point_distance(r.positions_m[0, i, :2], r.positions_m[-1, i, :2], c) - post.radius_m
        assert straight < D, f"{agent.id}: the straight path keeps {straight:.3f} m from the post; nothing to avoid"


# --------------------------------------------------------------------------- swaps


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("name", SWAPS)
def test_swap_defaults_succeed_without_violation(name, seed):
    m = mission(name)
    assert m.mpc.controller.architecture == "distributed" and m.mpc.avoidance.mode == "both"
    r = trial(name, seed)
    assert_reached(r, m)
    assert r.violation_steps() == 0, figures(r)
    assert r.min_pair_distance_m() >= m.mpc.avoidance.D, figures(r)


DECENTRALIZED = ("controller.architecture=decentralized", "avoidance.mode=both")


@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("name", SWAPS)
def test_swap_decentralized_succeeds_without_violation(name, seed):
    m = mission(name, DECENTRALIZED)
    assert m.mpc.controller.architecture == "decentralized" and m.mpc.avoidance.mode == "both"
    r = trial(name, seed, DECENTRALIZED)
    assert_reached(r, m)
    assert r.violation_steps() == 0, figures(r)
    assert r.min_pair_distance_m() >= m.mpc.avoidance.D, figures(r)
    # the override really changed the run (no plans are shared in the decentralized architecture)
    assert not np.array_equal(r.positions_m[: min(r.steps, 20)], trial(name, seed).positions_m[: min(r.steps, 20)])


# --------------------------------------------------------------------------- anchor and room


@pytest.mark.slow
def test_bebop_anchor_stays_put_and_the_room_holds():
    m = mission("bebop-3-anchor")
    r = trial("bebop-3-anchor", m.sim.seed)
    assert_reached(r, m)
    assert r.violation_steps() == 0, figures(r)
    assert int(r.fallbacks.sum()) == 0, figures(r)

    anchor = m.index("a3")
    assert not m.agents[anchor].controlled
    p = r.positions_m
    assert np.array_equal(p[:, anchor], np.broadcast_to(p[0, anchor], p[:, anchor].shape)), (
        f"anchor moved by up to {np.abs(p[:, anchor] - p[0, anchor]).max()} m"
    )
    assert np.array_equal(p[0, anchor], np.array(m.agents[anchor].start_m))
    assert not r.commands_m_s[:, anchor].any()
    # the controlled agents did fly (so "the anchor is still" says something)
    for i, a in enumerate(m.agents):
        if a.controlled:
            assert np.linalg.norm(p[-1, i] - p[0, i]) > 0.5, (a.id, p[0, i], p[-1, i])

    lo = np.array(m.mpc.workspace.min_m)
    hi = np.array(m.mpc.workspace.max_m)
    assert np.isfinite(lo).all() and np.isfinite(hi).all()
    below = (lo - 1e-6 - p).max()
    above = (p - hi - 1e-6).max()
    assert below <= 0 and above <= 0, f"outside the room by {max(below, above) + 1e-6:.3g} m (lo {lo}, hi {hi})"


# --------------------------------------------------------------------------- predefined path


def test_predefined_path_reference_on_the_post():
    ov = ("controller.reference=predefined_path",)
    m = mission("formation-4-post", ov)
    assert m.mpc.controller.reference == "predefined_path"
    r = trial("formation-4-post", m.sim.seed, ov)
    assert_reached(r, m)
    assert r.violation_steps() == 0, figures(r)
    assert r.min_obstacle_clearance_m() >= m.mpc.avoidance.D, figures(r)
    assert int(r.fallbacks.sum()) == 0, figures(r)
    # not the local-consensus run under another name
    base = trial("formation-4-post", m.sim.seed)
    k = min(r.steps, base.steps)
    assert not np.array_equal(r.positions_m[:k], base.positions_m[:k])


# --------------------------------------------------------------------------- seeds and noise


def test_same_seed_same_flight():
    m = mission("swap-square-2")
    assert m.sim.neighbor_noise_std_m > 0
    a = run_trial(m, 11)
    b = run_trial(m, 11)
    assert a.positions_m.shape == b.positions_m.shape
    assert np.array_equal(a.positions_m, b.positions_m)
    assert np.array_equal(a.commands_m_s, b.commands_m_s)


def test_other_seed_other_flight_with_noise():
    m = mission("swap-square-2")
    assert m.sim.neighbor_noise_std_m > 0
    a = run_trial(m, 11)
    b = run_trial(m, 12)
    k = min(a.steps, b.steps)
    assert k > 1
    diff = np.abs(a.positions_m[: k + 1] - b.positions_m[: k + 1]).max()
    assert diff > 1e-6, f"seeds 11 and 12 flew the same paths (max difference {diff} m)"


def test_seed_does_not_matter_without_noise():
    # the seed feeds only the neighbour noise: with none, the controllers are deterministic
    m = mission("swap-square-2", ("sim.neighbor_noise_std_m=0.0",))
    assert m.sim.neighbor_noise_std_m == 0
    a = run_trial(m, 11)
    b = run_trial(m, 12)
    assert np.array_equal(a.positions_m, b.positions_m)


def test_retime_keeps_the_per_tick_problem_and_a_bare_T_change_does_not():
    """`agentd retime`: formation-4-post on a 0.05 s clock with the scaled weights forms in
    the same ticks and stays put; with only T changed the formed fleet drifts off."""
    import numpy as np

    from agentd.config.mission import load_mission, retime_overrides
    from sim.batch.trial import run_trial

    path = ROOT / "deploy" / "missions" / "formation-4-post.toml"
    base = load_mission(path)
    scaled = load_mission(path, retime_overrides(base, 0.05) + ["sim.max_steps=400"])
    bare = load_mission(path, ["controller.T=0.05", "sim.max_steps=400"])
    r0 = run_trial(base, 1, settle_steps=0)
    rs = run_trial(scaled, 1, settle_steps=200)
    rb = run_trial(bare, 1, settle_steps=200)
    assert rs.reached_step is not None and abs(rs.reached_step - r0.reached_step) <= 2
    assert rs.violation_steps() == 0
    drift_scaled = np.linalg.norm(rs.positions_m[-1].mean(axis=0) - rs.positions_m[rs.reached_step].mean(axis=0))
    drift_bare = np.linalg.norm(rb.positions_m[-1].mean(axis=0) - rb.positions_m[rb.reached_step].mean(axis=0))
    assert drift_scaled < 0.1
    assert drift_bare > 1.0  # the reason retime exists


def test_retime_reproduces_the_slow_clock_polygon_file():
    from agentd.config.mission import load_mission, retime_overrides

    fast = load_mission(ROOT / "deploy" / "missions" / "swap-polygon-30.toml")
    slow = load_mission(ROOT / "deploy" / "missions" / "swap-polygon-30-t100.toml")
    again = load_mission(ROOT / "deploy" / "missions" / "swap-polygon-30.toml", retime_overrides(fast, 0.1))
    assert again.mpc == slow.mpc
