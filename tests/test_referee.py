"""The referee's geometry (agentd/agent/referee.py) against known answers and dense sampling, and
the batch simulator's use of it: closest approaches between ticks, the settle period, one
neighbour policy for the daemon and the simulator."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from agentd.control.settings import Obstacle, Workspace
from agentd.config.mission import load_mission
from agentd.agent.neighbors import judge_neighbour
from agentd.config.machine_settings import DaemonSettings
from agentd.agent.referee import Referee, closest_on_segments, path_minima, workspace_excursion_m
from sim.batch.trial import run_trial
from sim.plants import PlantSpec

MISSIONS = Path(__file__).resolve().parent.parent / "deploy" / "missions"


def test_head_on_crossing_between_ticks_is_seen():
    # two points swap through each other within one tick: at both ticks they are 2 m apart
    p0 = np.array([[-1.0, 0, 1], [1.0, 0, 1]])
    p1 = np.array([[1.0, 0, 1], [-1.0, 0, 1]])
    pair, _, _ = path_minima(np.stack([p0, p1]))
    assert pair[0, 1] == pytest.approx(0.0, abs=1e-12)
    # offset by 0.3 m sideways: the closest approach is 0.3 m, at mid-tick
    p0[1, 1] = p1[1, 1] = 0.3
    pair, _, _ = path_minima(np.stack([p0, p1]))
    assert pair[0, 1] == pytest.approx(0.3)
    assert pair[1, 0] == pair[0, 1] and math.isinf(pair[0, 0])


def test_segment_minimum_matches_dense_sampling():
    rng = np.random.default_rng(4)
    r0 = rng.normal(size=(500, 2))
    r1 = rng.normal(size=(500, 2))
    exact = closest_on_segments(r0, r1)
    s = np.linspace(0, 1, 20001)[:, None, None]
    dense = np.linalg.norm(r0 + s * (r1 - r0), axis=-1).min(axis=0)
    assert np.all(exact <= dense + 1e-12)  # never above any sample
    assert np.max(dense - exact) < 1e-6  # and the samples converge to it
    # zero-length segments: the distance of the point
    assert closest_on_segments(r0[:3], r0[:3]) == pytest.approx(np.linalg.norm(r0[:3], axis=1))


def test_obstacle_clearance_and_workspace_on_a_path():
    post = Obstacle(center_xy_m=(0.0, 0.0), radius_m=0.1)
    path = np.array([[[-1.0, 0.2, 1.0]], [[1.0, 0.2, 1.0]], [[1.0, 2.5, 1.0]]])  # (3, 1, 3): passes 0.2 m from the axis
    _, clear, _ = path_minima(path, [post])
    assert clear[0, 0] == pytest.approx(0.1)
    room = Workspace(min_m=(-2.0, -2.0, 0.0), max_m=(2.0, 2.0, 3.0))
    assert workspace_excursion_m(path, room)[0] == pytest.approx(0.5)  # y = 2.5 against 2.0


def test_referee_accumulates_and_counts_violations():
    ref = Referee(2, 0.5)
    far = np.array([[[0.0, 0, 1], [2.0, 0, 1]], [[0.0, 0, 1], [1.5, 0, 1]]])
    assert ref.observe(far)[0] == pytest.approx(1.5)
    near = np.array([[[0.0, 0, 1], [1.5, 0, 1]], [[0.0, 0, 1], [-1.5, 0.4, 1]]])  # passes 0.2 m from a1 mid-piece
    dmin, _ = ref.observe(near)
    assert dmin < 0.5 and ref.violations == 1 and ref.closest_pair == (0, 1)
    assert ref.min_pair_m == pytest.approx(dmin)


def test_batch_referee_is_never_above_the_ticks_and_catches_a_crossing():
    m = load_mission(MISSIONS / "swap-square-2.toml", ["avoidance.mode=soft", "sim.max_steps=150"])
    r = run_trial(m, 1)
    at_ticks = r.min_pair_distance_m()
    between = r.min_pair_distance_continuous_m()
    assert between <= at_ticks + 1e-12
    # the per-interval minimum is bounded by both of its ends
    d = r.pair_distances_m()[:, 0, 1]
    assert np.all(r.pair_min_between_m <= np.minimum(d[:-1], d[1:]) + 1e-12)
    assert r.violation_steps_continuous() >= r.violation_steps() - 1  # every bad tick ends or starts a bad interval


def test_batch_settle_period_is_flown_and_judged():
    m = load_mission(MISSIONS / "formation-4-post.toml", ["sim.settle_s=0.5"])
    r = run_trial(m, 1)
    assert r.reached_step is not None
    assert r.steps == r.reached_step + round(0.5 / m.mpc.controller.T)
    assert r.settle_steps == 50
    assert r.violation_steps_after_formation() == 0
    r0 = run_trial(m, 1, settle_steps=0)
    assert r0.steps == r0.reached_step == r.reached_step


def test_dynamic_plant_is_judged_at_its_internal_steps():
    assert PlantSpec(kind="dynamic", rate_hz=1000).substeps(0.05) == 50
    assert PlantSpec(kind="kinematic").substeps(0.1) == 1
    assert PlantSpec(kind="kinematic", tau_s=0.1).substeps(0.1) == 20
    m = load_mission(MISSIONS / "formation-4-post.toml", ["controller.T=0.05", "sim.max_steps=80", "sim.settle_s=0"])
    r = run_trial(m, 1, plant=PlantSpec(kind="dynamic"))
    assert r.pair_min_between_m.shape == (r.steps,)
    d = r.pair_distances_m()
    iu = np.triu_indices(4, 1)
    ends = d[:, iu[0], iu[1]].min(axis=1)
    assert np.all(r.pair_min_between_m <= np.minimum(ends[:-1], ends[1:]) + 1e-9)


def test_one_neighbour_policy_for_daemon_and_simulator():
    d = DaemonSettings(stale_policy="obstacle", lost_policy="land", stale_limit_ticks=5)
    fresh = judge_neighbour(False, 1, d, 0.05, 0.1)
    assert fresh.policy is None and fresh.use_plan and fresh.avoid and fresh.clearance_m == 0.0
    stale = judge_neighbour(False, 6, d, 0.05, 0.1)
    assert stale.policy == "obstacle" and stale.reason == "stale" and not stale.use_plan and stale.avoid
    assert stale.clearance_m == pytest.approx(0.2 + 5 * 0.05)
    lost = judge_neighbour(True, 1, d, 0.05, 0.1)
    assert lost.policy == "land" and not lost.avoid


def test_batch_lost_policy_land_lands_the_agent():
    # a2 crashes at 0.3 s; with lost_policy = land its neighbours land where they are (the daemon's policy)
    m = load_mission(MISSIONS / "swap-square-4.toml",
                     ["sim.max_steps=300", "faults.crashes=[{agent=\"a2\", start_s=0.3, duration_s=10.0}]"])
    r = run_trial(m, 1, daemon=DaemonSettings(lost_policy="land"))
    z = r.positions_m[-1, :, 2]
    others = [i for i, a in enumerate(r.ids) if a != "a2"]
    assert np.all(z[others] == pytest.approx(0.0, abs=1e-9))  # landed
    assert r.positions_m[0, others, 2].min() > 0.5  # they started in the air


def test_stream_referee_on_unsynchronised_truth_streams():
    # a1 flies east along y = 0 at 1 m/s, a2 west along y = 0.3: they pass 0.3 m apart at
    # t = 1 s. Samples at 100 Hz with phases 0 and 3.7 ms, fed in chunks as a bus delivers them.
    from agentd.agent.referee import StreamReferee

    ref = StreamReferee(["a1", "a2"], 0.5)
    assert not ref.started and ref.silent() == ["a1", "a2"]
    t1 = np.arange(0.0, 2.0, 0.01)
    t2 = np.arange(0.0037, 2.0, 0.01)
    for k in range(0, len(t1), 7):
        for t in t1[k:k + 7]:
            ref.add("a1", 1000.0 + t, (t - 1.0, 0.0, 1.0))
        for t in t2[k:k + 7]:
            ref.add("a2", 1000.0 + t, (1.0 - t, 0.3, 1.0))
        ref.advance()
    snap = ref.snapshot()
    assert snap["min_distance_continuous_m"] == pytest.approx(0.3, abs=1e-3)
    assert snap["closest_pair_continuous"] == ["a1", "a2"]
    # below D = 0.5 while |2 (t - 1)| < 0.4: 0.4 s
    assert snap["violation_s_continuous"] == pytest.approx(0.4, abs=0.02)
    assert snap["truth_judged_s"] > 1.9 and snap["truth_gap_steps"] == {}
    ref.add("a3", 1.0, (0, 0, 0))  # not of this fleet: ignored
    assert snap["truth_samples"] == len(t1) + len(t2)


def test_stream_referee_waits_for_every_vehicle_and_counts_a_gap():
    from agentd.agent.referee import StreamReferee

    ref = StreamReferee(["a1", "a2"], 0.5, gap_s=0.2)
    for t in np.arange(0, 1, 0.01):
        ref.add("a1", t, (0, 0, 1))
    ref.advance()
    assert not ref.started and ref.snapshot()["min_distance_continuous_m"] is None  # a2 silent: nothing judged
    ref.add("a2", 0.0, (3, 0, 1))
    ref.add("a2", 0.05, (3, 0, 1))  # then a2's stream stops
    for t in np.arange(1, 2, 0.01):
        ref.add("a1", t, (0, 0, 1))
    ref.advance()
    snap = ref.snapshot()
    assert snap["min_distance_continuous_m"] == pytest.approx(3.0)
    assert snap["truth_gap_steps"].get("a2", 0) > 100  # judged at its last sample for most of 2 s


def test_stream_referee_judges_only_the_flight_window():
    from agentd.agent.referee import StreamReferee

    ref = StreamReferee(["a1", "a2"], 0.5, start_s=math.inf)
    for t in np.arange(0, 1, 0.01):  # on the ground, side by side 0.2 m apart, before the start
        ref.add("a1", t, (0, 0, 0))
        ref.add("a2", t, (0.2, 0, 0))
    ref.advance()
    assert not ref.started
    ref.start_s = 1.0
    for t in np.arange(1, 2, 0.01):  # airborne and 2 m apart from the start on
        ref.add("a1", t, (0, 0, 1))
        ref.add("a2", t, (2.0, 0, 1))
    ref.end_s = 1.5
    for t in np.arange(2, 3, 0.01):  # after the stop: landing, no longer judged
        ref.add("a1", t, (0, 0, 0))
        ref.add("a2", t, (0.2, 0, 0))
    ref.advance()
    snap = ref.snapshot()
    assert snap["min_distance_continuous_m"] == pytest.approx(2.0, abs=0.05)  # the 0.2 m before and after never counted
    assert snap["truth_judged_s"] == pytest.approx(0.5, abs=0.02)
