"""Moving formations (issue 17): the path, its checks, the controller in the path's frame,
leaders and followers, formation changes while moving, and a fleet that holds when blocked.
Everything here runs in the batch simulator (the daemons' side is in test_moving_fleet.py)."""

from __future__ import annotations

from dataclasses import replace

import math

import numpy as np
import pytest

from agentd.agent.moving import BlockedWatch, ConstantVelocity
from agentd.config.mission import MissionError, load_mission, parse_mission
from agentd.control.errors import InvalidSettings
from agentd.control.path import FormationPath, PathSettings, rotate_offsets
from fleetlib import MISSIONS
from sim.batch.moving import generated_mission, moving_figures
from sim.batch.trial import run_trial
from sim.plants import PlantSpec


def _mission(path: dict, agents=None, **tables) -> dict:
    return {
        "mission": {"name": "m"},
        "controller": {"T": 0.1, "Hp": 15, "Hu": 10, **tables.pop("controller", {})},
        "path": path,
        "agents": agents or [{"id": "a1", "start": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}],
        **tables,
    }


def _write(tmp_path, data: dict):
    import tomli_w

    p = tmp_path / "m.toml"
    p.write_bytes(tomli_w.dumps(data).encode())
    return p


# --------------------------------------------------------------------------- the path


def test_a_path_at_a_speed_passes_its_waypoints_on_time_after_its_hold():
    ps = PathSettings(waypoints_m=((0, 0, 1), (3, 0, 1), (3, 4, 1)), speed_m_s=0.5, hold_s=2.0)
    p = FormationPath.from_settings(ps, 0.1, start_k=10)
    assert p.duration_s == pytest.approx(2.0 + 7 / 0.5) and p.length_m == pytest.approx(7.0)
    P, th = p.frame(10, 1)
    assert np.allclose(P[0], [0, 0, 1]) and th[0] == 0.0
    assert np.allclose(p.frame(10 + 20 + 30, 1)[0][0], [1.5, 0, 1])  # hold 20 ticks, then 3 s at 0.5 m/s
    assert np.allclose(p.frame(10 + 20 + 60, 1)[0][0], [3, 0, 1])
    assert np.allclose(p.frame(10 + 20 + 140, 1)[0][0], [3, 4, 1])
    assert np.allclose(p.frame(10_000, 1)[0][0], [3, 4, 1]) and np.allclose(p.frame(-5, 1)[0][0], [0, 0, 1])
    assert np.allclose(p.velocity(10 + 20 + 61), [0, 0.5, 0]) and not p.moving_at(15) and p.moving_at(35)
    assert not p.moving_at(10 + 20 + 140)


def test_timed_headings_and_laps():
    ps = PathSettings(waypoints_m=((0, 0, 1), (2, 0, 1), (0, 0, 1)), times_s=(0.0, 4.0, 6.0), headings_deg=(0.0, 90.0, 90.0), laps=2)
    p = FormationPath.from_settings(ps, 0.1)
    assert p.duration_s == pytest.approx(12.0) and len(p.points_m) == 5
    P, th = p.frame(20, 1)  # 2 s: half way on the first leg, half way through the turn
    assert np.allclose(P[0], [1, 0, 1]) and th[0] == pytest.approx(math.radians(45))
    assert np.allclose(p.frame(100, 1)[0][0], [2, 0, 1])  # the second lap's far end at 10 s
    d = rotate_offsets(np.array([1.0, 0.0, 0.5]), np.array([math.pi / 2]))
    assert np.allclose(d, [[0.0, 1.0, 0.5]])


def test_a_command_continues_the_path_from_where_its_reference_is():
    p = FormationPath.from_settings(PathSettings(waypoints_m=((0, 0, 1), (10, 0, 1)), speed_m_s=1.0), 0.1)
    q = p.then(40, np.array([[4.0, 3.0, 1.0]]), speed_m_s=1.0)
    assert np.allclose(q.frame(40, 1)[0][0], [4, 0, 1]) and np.allclose(q.frame(70, 1)[0][0], [4, 3, 1])
    assert np.allclose(p.frame(40, 1)[0][0], q.frame(40, 1)[0][0])  # no jump at the command's tick


@pytest.mark.parametrize("kw, key", [
    (dict(waypoints_m=((0, 0, 1), (1, 0, 1))), "speed"),
    (dict(waypoints_m=((0, 0, 1), (1, 0, 1)), speed_m_s=1.0, times_s=(0.0, 1.0)), "times"),
    (dict(waypoints_m=((0, 0, 1), (1, 0, 1)), times_s=(0.0, 0.0)), "times"),
    (dict(waypoints_m=((0, 0, 1), (1, 0, 1)), times_s=(1.0, 2.0)), "times"),
    (dict(waypoints_m=((0, 0, 1), (1, 0, 1)), speed_m_s=1.0, headings_deg=(0.0,)), "headings"),
    (dict(waypoints_m=((0, 0, 1), (1, 0, 1)), speed_m_s=1.0, laps=2), "laps"),
    (dict(waypoints_m=((0, 0, 1), (0, 0, 1)), speed_m_s=1.0), "waypoints"),
])
def test_bad_paths_name_their_key(kw, key):
    with pytest.raises(InvalidSettings) as e:
        PathSettings(**kw)
    assert e.value.field == f"path.{key}"


def _post_path(tmp_path, waypoint, **extra):
    data = _mission({"waypoints": [[0.0, 0.0, 1.0], waypoint], "speed": 0.5}, obstacles=[{"center": [3.0, 0.0], "radius": 0.2}],
                    workspace={"min": [-2.0, -2.0, 0.2], "max": [6.0, 2.0, 3.0]}, **extra)
    return _write(tmp_path, data)


def test_a_waypoint_in_a_post_grown_by_D_is_refused_with_its_name(tmp_path):
    with pytest.raises(MissionError) as e:
        load_mission(_post_path(tmp_path, [3.0, 0.6, 1.0]))
    assert e.value.key == "path.waypoints[1]" and "obstacles[0]" in str(e.value) and "grown by D" in str(e.value)


def test_a_path_whose_slots_leave_the_workspace_is_refused(tmp_path):
    with pytest.raises(MissionError) as e:
        load_mission(_post_path(tmp_path, [5.9, 1.5, 1.0], agents=[
            {"id": "a1", "start": [0.0, 0.0, 1.0], "offset": [0.0, 0.6, 0.0]},
            {"id": "a2", "start": [0.0, -0.6, 1.0], "offset": [0.0, -0.6, 0.0]}]))
    assert e.value.key == "path.waypoints[1]" and "leaves the workspace" in str(e.value)


def test_a_path_faster_than_the_inputs_is_refused(tmp_path):
    with pytest.raises(MissionError) as e:
        load_mission(_post_path(tmp_path, [5.0, 1.0, 1.0], controller={"u_min": -0.3, "u_max": 0.3}))
    assert e.value.key == "path.waypoints[1]" and "input bound 0.3" in str(e.value)


def test_mission_level_path_errors():
    two = [{"id": "a1", "start": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]},
           {"id": "a2", "start": [1.0, 0.0, 1.0], "offset": [1.0, 0.0, 0.0]}]
    cases = [
        ({"waypoints": [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]], "speed": 0.5, "agents": ["a9"]}, "path.agents"),
        ({"waypoints": [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]], "speed": 0.5,
          "formations": [{"at_s": 1.0, "offsets": [[0.0, 0.0, 0.0]]}]}, "path.formations[0].offsets"),
        ({"waypoints": [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]], "speed": 0.5,
          "formations": [{"at_s": 1.0, "offsets": [[0.0, 0.0, 0.0], [0.2, 0.0, 0.0]]}]}, "path.formations[0].offsets"),
        ({"formations": [{"at_s": 1.0, "offsets": [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]}]}, "path.formations"),
    ]
    for path, key in cases:
        with pytest.raises(MissionError) as e:
            parse_mission(_mission(path, two), "m.toml")
        assert e.value.key == key, (path, str(e.value))
    # a leader listens to nobody: allowed only because it tracks the path
    lead = [dict(two[0], listens_to=[]), dict(two[1], listens_to=["a1"])]
    m = parse_mission(_mission({"waypoints": [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]], "speed": 0.5, "agents": ["a1"]}, lead))
    assert m.path_trackers == {"a1"}
    with pytest.raises(MissionError) as e:
        parse_mission(_mission({}, lead))
    assert e.value.key == "agents[0].listens_to"


# --------------------------------------------------------------------------- the controller in the path's frame


@pytest.mark.parametrize("form, after, tol", [("planes", 30, 1e-6), ("per_step", 80, 5e-3)])
def test_one_agent_flies_a_straight_path_on_its_slot(form, after, tol):
    """In the path's frame (docs/controller/moving.md): the input weighed relative to the
    slot's motion and the reference brought to rest with a plan of the planes, an agent on
    its slot at the reference's speed stays on it: no steady lag, no lead. (The thesis's rows
    have no rest at the plan's end: their start-up transient decays more slowly.)"""
    m = parse_mission(_mission({"waypoints": [[0.0, 0.0, 1.0], [12.0, 0.0, 1.0]], "speed": 1.0, "hold_s": 1.0},
                               controller={"u_min": -2.0, "u_max": 2.0}, avoidance={"hard_form": form}, sim={"max_steps": 200}))
    r = run_trial(m, 0)
    e = np.linalg.norm(r.positions_m - r.slots_m(), axis=2)[:, 0]
    steady = np.asarray(r.moving) & (np.arange(len(e)) > after)
    assert steady.sum() > 40 and e[steady].max() < tol, e[steady].max()


def test_the_hexagon_flies_its_lap_on_its_slots_kinematic_and_dynamic():
    m = load_mission(MISSIONS / "hexagon-6-path.toml")
    for plant, rms_max in (("kinematic", 0.05), ("dynamic", 0.2)):
        r = run_trial(m, 0, plant=PlantSpec(kind=plant))
        f = moving_figures(r, m)
        assert f["violation_steps"] == 0 and f["closest_pair_m"] >= m.mpc.avoidance.D, (plant, f)
        assert f["rms_slot_error_m"] < rms_max, (plant, f)  # measured 0.004 and 0.064
        assert abs(f["lap_ratio"] - 1.0) < 0.1 and f["held_s"] is None, (plant, f)
        assert f["min_post_clearance_m"] >= m.mpc.avoidance.D, (plant, f)


def test_planes_share_a_pairs_room_alike_from_both_sides():
    """The two agents of a pair draw one plane from the same published plans and the same
    path: the room the one behind takes is the room the one ahead gives."""
    m = load_mission(MISSIONS / "hexagon-6-path.toml")
    from agentd.agent.build import build_controller
    from agentd.control.mpc import _Neighbor

    a, b = build_controller(m, "a1"), build_controller(m, "a2")
    rng = np.random.default_rng(3)
    for ctl in (a, b):
        ctl._path_dirs = np.tile([1.0, 0.0], (ctl.Hp, 1))  # the reference moving along +x
    Pa = np.array([0.0, 0.0]) + rng.normal(0, 0.05, (a.Hp, 2))
    Pb = np.array([1.0, 0.2]) + rng.normal(0, 0.05, (a.Hp, 2))
    d = Pa - Pb
    n = d / np.linalg.norm(d, axis=1)[:, None]
    nb_b = _Neighbor("a2", np.zeros(3), np.zeros(3), None, 1, True, 0.0)
    nb_a = _Neighbor("a1", np.zeros(3), np.zeros(3), None, 1, True, 0.0)
    Oa = a._plane_origins(Pa[None], Pb[None], n[None], [0], [nb_b])[0]
    Ob = b._plane_origins(Pb[None], Pa[None], -n[None], [0], [nb_a])[0]
    assert np.allclose(Oa, Ob)
    mid = 0.5 * (Pa + Pb)
    assert ((Oa - mid) * (Pb - Pa)).sum(axis=1).min() > 0  # a1, behind along +x, has its side moved towards a2
    # another path on the neighbour's side (a path command it has not taken yet): the midpoint
    Oc = a._plane_origins(Pa[None], Pb[None], n[None], [0], [nb_b._replace(path_seq=7)])[0]
    assert np.allclose(Oc, mid)


def test_a_leader_and_its_follower_share_no_room_while_two_followers_do():
    """A follower behind its leader takes none of the leader's room (the plane through the
    midpoint of their plans, drawn alike from both sides); two followers listening to each
    other share it as any two peers on the path do. Before, a follower behind pushed its
    leader ahead of its reference, and the followers with it (docs/controller/moving.md)."""
    m = load_mission(MISSIONS / "bebop-3-leader.toml")
    from agentd.agent.build import build_controller
    from agentd.control.mpc import _Neighbor

    ctl = {a: build_controller(m, a) for a in ("a1", "a2", "a3")}
    for c in ctl.values():
        c._path_dirs = np.tile([1.0, 0.0], (c.Hp, 1))  # the reference moving along +x
    rng = np.random.default_rng(5)
    P = {"a3": np.array([0.0, 0.9]), "a1": np.array([-0.6, 1.3]), "a2": np.array([-1.5, 1.1])}  # a2 behind a1
    P = {a: p + rng.normal(0, 0.02, (ctl["a1"].Hp, 2)) for a, p in P.items()}

    def origin(me: str, other: str):
        d = P[me] - P[other]
        n = d / np.linalg.norm(d, axis=1)[:, None]
        nb = _Neighbor(other, np.zeros(3), np.zeros(3), None, 1, other in m.agents[m.index(me)].listens_to, 0.0)
        return ctl[me]._plane_origins(P[me][None], P[other][None], n[None], [0], [nb])[0]

    for follower in ("a1", "a2"):  # behind the leader along +x: the midpoint, from both sides
        mid = 0.5 * (P["a3"] + P[follower])
        assert np.allclose(origin("a3", follower), mid) and np.allclose(origin(follower, "a3"), mid)
    O12, O21 = origin("a1", "a2"), origin("a2", "a1")  # peers: the share applies, alike from both sides
    assert np.allclose(O12, O21)
    assert (O12 - 0.5 * (P["a1"] + P["a2"]))[:, 0].min() > 0.01  # moved towards a1, ahead: a2 behind takes room


# --------------------------------------------------------------------------- leaders and followers


def test_followers_keep_their_slots_beside_a_leader_told_by_plan_or_at_constant_velocity():
    base = load_mission(MISSIONS / "bebop-3-leader.toml")
    for extra, follow_max in (((), 0.05), (("agents[2].shares_plan=false",), 0.12)):  # measured 0.014 and 0.061
        m = load_mission(MISSIONS / "bebop-3-leader.toml", list(extra)) if extra else base
        r = run_trial(m, 0)
        f = moving_figures(r, m)
        assert f["leader"] == "a3" and f["rms_follower_error_m"] < follow_max, (extra, f)
        assert f["violation_steps"] == 0 and f["workspace_excursion_m"] == 0.0, (extra, f)
        assert f["min_post_clearance_m"] >= m.mpc.avoidance.D, (extra, f)
    # a recording has no true motion between the ticks: the room is judged at the ticks (it read 0
    # for a leader recorded 0.13 m through a wall)
    pos = r.positions_m.copy()
    pos[len(pos) // 2, 2, 1] = m.mpc.workspace.max_m[1] + 0.13
    rec = replace(r, positions_m=pos, excursion_between_m=None)
    assert abs(moving_figures(rec, m)["workspace_excursion_m"] - 0.13) < 1e-9


def test_constant_velocity_from_recent_positions():
    cv = ConstantVelocity(0.1)
    assert np.allclose(cv.add(0, [0.0, 0.0, 1.0]), 0.0)
    for k in range(1, 8):
        v = cv.add(k, [0.03 * k, -0.01 * k, 1.0])
    assert np.allclose(v, [0.3, -0.1, 0.0])
    assert np.allclose(cv.add(3, [5.0, 5.0, 1.0]), 0.0)  # time went back: a new estimate


# --------------------------------------------------------------------------- formation changes, blocked fleets, generated missions


def test_a_formation_changes_while_moving_at_the_same_tick_for_everyone(tmp_path):
    agents = [{"id": f"a{i + 1}", "start": [x, y, 1.0], "offset": [x, y, 0.0]}
              for i, (x, y) in enumerate([(-0.6, -0.6), (0.6, -0.6), (-0.6, 0.6), (0.6, 0.6)])]
    line = [[0.0, -1.8, 0.0], [0.0, -0.6, 0.0], [0.0, 1.8, 0.0], [0.0, 0.6, 0.0]]  # a line across the way
    m = parse_mission(_mission({"waypoints": [[0.0, 0.0, 1.0], [8.0, 0.0, 1.0]], "speed": 0.5, "hold_s": 1.0,
                                "formations": [{"at_s": 5.0, "offsets": line}]}, agents, sim={"max_steps": 300},
                               workspace={"min": [-3.0, -3.0, 0.2], "max": [11.0, 3.0, 3.0]}))
    r = run_trial(m, 0)
    f = moving_figures(r, m)
    assert f["violation_steps"] == 0 and f["held_s"] is None, f
    k = 50
    assert np.allclose(r.offsets_by_step_m[k - 1, 0], [-0.6, -0.6, 0.0]) and np.allclose(r.offsets_by_step_m[k, 0], line[0])
    end = np.linalg.norm(r.positions_m[-1] - r.slots_m()[-1], axis=1)
    assert end.max() < 0.1, end  # flown into the line on the way


def test_a_fleet_that_cannot_pass_holds_and_says_why():
    """A wall of posts across the path with gaps narrower than 2 D: the fleet cannot
    follow; it holds (never closer than D to a post or a neighbour) and the reason names the agent."""
    posts = [{"center": [4.0, y], "radius": 0.2} for y in np.arange(-3.0, 3.01, 1.0).tolist()]
    agents = [{"id": "a1", "start": [0.0, -0.5, 1.0], "offset": [0.0, -0.5, 0.0]},
              {"id": "a2", "start": [0.0, 0.5, 1.0], "offset": [0.0, 0.5, 0.0]}]
    m = parse_mission(_mission({"waypoints": [[0.0, 0.0, 1.0], [8.0, 0.0, 1.0]], "speed": 0.5, "hold_s": 1.0}, agents,
                               obstacles=posts, sim={"max_steps": 300}))
    r = run_trial(m, 0)
    f = moving_figures(r, m)
    assert f["held_s"] is not None and "blocked, the fleet holds" in f["held_reason"], f
    assert f["held_reason"].split(":")[0] in ("a1", "a2")
    assert f["violation_steps"] == 0 and f["min_post_clearance_m"] >= m.mpc.avoidance.D, f
    assert r.positions_m[-1, :, 0].max() < 4.0  # still before the wall


def test_blocked_watch_needs_the_lag_and_no_progress():
    w = BlockedWatch(0.1, 1.0)
    # squeezing past: the lag rises past the limit and falls back, with progress: no hold
    # (it flies at 40 % of the reference's 0.5 m/s past a post for 5 s, then catches up)
    lags = [0.03 * k if k < 50 else max(0.0, 1.5 - 0.05 * (k - 50)) for k in range(90)]
    assert all(w.update(k, lag, lag, 0.5, "a1") is None for k, lag in enumerate(lags))
    # stuck: the lag grows with the reference, beyond the limit
    w = BlockedWatch(0.1, 1.0)
    out = [w.update(k, 0.05 * k, 0.05 * k, 0.5, "a1") for k in range(60)]
    first = next(k for k, o in enumerate(out) if o is not None)
    assert 20 < first <= 41 and out[first].startswith("a1: ")


@pytest.mark.parametrize("n, seed", [(3, 0), (4, 1), (5, 2)])
def test_generated_moving_missions_never_come_closer_than_D(n, seed):
    """Rings and grids on random paths with posts near them (sim.batch.moving.generated_mission):
    on the true motion between the ticks, no pair closer than D, no agent within D of a post,
    none outside the room, whether the fleet arrives, holds, or leaves one agent stuck behind
    a post (sim.batch.moving --generated counts each; docs/results/moving.md)."""
    m = generated_mission(n, seed)
    r = run_trial(m, 0)
    f = moving_figures(r, m)
    assert f["violation_steps"] == 0 and f["closest_pair_m"] >= m.mpc.avoidance.D, f
    assert f["min_post_clearance_m"] is None or f["min_post_clearance_m"] >= m.mpc.avoidance.D, f
    assert f["workspace_excursion_m"] == 0.0, f
