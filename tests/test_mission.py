"""Mission files: the shipped missions, validation errors, overrides, robustness."""

from __future__ import annotations

import copy
import itertools
import json
import math
import pickle
import re
import runpy
import tomllib

import numpy as np
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agentd.control.settings import Obstacle
from agentd.config.mission import (
    AgentSpec,
    Mission,
    MissionError,
    SimSettings,
    apply_overrides,
    known_keys,
    load_mission,
    mission_to_dict,
    parse_mission,
    retime_overrides,
)

ROOT = Path(__file__).resolve().parents[1]
MISSIONS_DIR = ROOT / "deploy" / "missions"
MISSIONS = sorted(MISSIONS_DIR.glob("*.toml"))
SWAPS = [p for p in MISSIONS if p.name.startswith("swap-")]
DOC = ROOT / "docs" / "reference" / "mission.md"  # the mission file reference page


def by_name(name: str) -> Mission:
    return load_mission(MISSIONS_DIR / f"{name}.toml")


# --------------------------------------------------------------------------- shipped missions


def test_the_thesis_missions_are_all_there():
    names = {p.stem for p in MISSIONS}
    assert {
        "swap-square-2",
        "swap-square-3",
        "swap-square-4",
        "swap-polygon-30",
        "formation-4-post",
        "formation-4-post-connectivity",
        "bebop-3-anchor",
    } <= names


@pytest.mark.parametrize("path", MISSIONS, ids=lambda p: p.name)
def test_every_mission_file_loads_and_round_trips_through_json(path):
    m = load_mission(path)
    assert m.name == path.stem
    assert m.fleet == m.name
    assert m.source == str(path)
    assert m.description
    text = json.dumps(mission_to_dict(m), allow_nan=False)  # strict JSON: no NaN/Infinity tokens
    again = parse_mission(json.loads(text), str(path))
    assert again == m


def test_the_slow_clock_polygon_is_the_same_problem_per_tick():
    """swap-polygon-30-t100 = swap-polygon-30 on a 0.1 s clock: u x 0.1, gamma x 100, so the
    displacement per tick and the cost in displacement units (gamma / T^2) are unchanged."""
    from dataclasses import replace

    fast = load_mission(MISSIONS_DIR / "swap-polygon-30.toml")
    slow = load_mission(MISSIONS_DIR / "swap-polygon-30-t100.toml")
    cf, cs = fast.mpc.controller, slow.mpc.controller
    assert cs.T == pytest.approx(10 * cf.T)
    assert np.allclose(np.array(cs.u_max) * cs.T, np.array(cf.u_max) * cf.T)
    assert np.allclose(np.array(cs.u_min) * cs.T, np.array(cf.u_min) * cf.T)
    assert cs.gamma / cs.T**2 == pytest.approx(cf.gamma / cf.T**2)
    assert cs.beta == cf.beta
    same = replace(cs, T=cf.T, gamma=cf.gamma, u_min=cf.u_min, u_max=cf.u_max)
    assert same == cf
    assert slow.mpc.avoidance == fast.mpc.avoidance and slow.agents == fast.agents and slow.sim == fast.sim


#: shipped missions that are not the thesis's chapter 4 experiments (their own settings)
NOT_CHAPTER_4 = ("bebop-3-anchor", "swap-polygon-30-t100", "hexagon-6-path", "bebop-3-leader", "reshape-12-moving")


@pytest.mark.parametrize("path", [p for p in MISSIONS if p.stem not in NOT_CHAPTER_4], ids=lambda p: p.name)
def test_chapter_4_missions_share_the_thesis_settings(path):
    m = load_mission(path)
    c = m.mpc.controller
    assert (c.T, c.Hp, c.Hu, c.Hw) == (0.01, 15, 10, 1)
    assert (c.architecture, c.reference, c.neighbor_prediction) == ("distributed", "local_consensus", "shifted_plan")
    assert c.gamma / (c.beta * c.T**2) == pytest.approx(30.0)  # our tuning: ~50-70 iterations
    assert c.u_min == (-5.0, -5.0, -5.0) and c.u_max == (5.0, 5.0, 5.0)
    assert not c.adaptive_beta.enabled
    a = m.mpc.avoidance
    assert (a.mode, a.D, a.k_d) == ("both", 0.5, 10.0)
    assert (a.hard_form, a.linearization) == ("per_step", "shifted_plan") and a.margin in (0.1, 0.15)
    assert m.sim == SimSettings(max_steps=m.sim.max_steps, neighbor_noise_std_m=0.02, formation_tolerance_m=0.05, seed=1)
    ids = m.ids
    for agent in m.agents:
        assert agent.controlled
        assert agent.start_m[2] == 1.0 and agent.offset_m[2] == 0.0
        assert agent.listens_to == tuple(j for j in ids if j != agent.id)  # fully connected
    assert not m.mpc.workspace.bounded


@pytest.mark.parametrize("name, n", [("swap-square-2", 2), ("swap-square-4", 4)])
def test_square_swaps_end_on_the_opposite_corners(name, n):
    m = by_name(name)
    assert len(m.agents) == n and m.sim.max_steps == 400
    # consensus keeps the mean of z_i = x_i - d_i: final x_i = mean(z) + d_i
    z = [sum(a.start_m[k] - a.offset_m[k] for a in m.agents) / n for k in range(3)]
    for a in m.agents:
        final = tuple(z[k] + a.offset_m[k] for k in range(3))
        opposite = (2.0 - a.start_m[0], 2.0 - a.start_m[1], 1.0)
        assert final == pytest.approx(opposite)


def test_square_3_offsets_are_goals_minus_their_centroid():
    m = by_name("swap-square-3")
    goals = {"a1": (2, 2), "a2": (0, 2), "a3": (0, 0)}
    cx, cy = 2 / 3, 4 / 3
    assert m.ids == ("a1", "a2", "a3")
    for a in m.agents:
        gx, gy = goals[a.id]
        assert a.offset_m == pytest.approx((gx - cx, gy - cy, 0.0), abs=1e-15)
    assert [a.start_m for a in m.agents] == [(0.0, 0.0, 1.0), (2.0, 0.0, 1.0), (2.0, 2.0, 1.0)]


def test_polygon_has_30_agents_on_a_circle_with_side_4D():
    m = by_name("swap-polygon-30")
    D = m.mpc.avoidance.D
    assert m.ids == tuple(f"a{k:02d}" for k in range(1, 31))
    assert m.sim.max_steps == 2000
    R = 4 * D / (2 * math.sin(math.pi / 30))
    for k, a in enumerate(m.agents, start=1):
        x, y, z = a.start_m
        assert math.hypot(x, y) == pytest.approx(R, abs=2e-6)
        angle = 2 * math.pi * k / 30
        assert (x, y) == pytest.approx((R * math.cos(angle), R * math.sin(angle)), abs=1e-6)
        assert z == 1.0
        assert a.offset_m == (-x + 0.0, -y + 0.0, 0.0)  # goal = antipode, centroid 0
    for a, b in zip(m.agents, m.agents[1:] + m.agents[:1]):
        assert math.dist(a.start_m, b.start_m) == pytest.approx(4 * D, abs=1e-5)


def test_polygon_file_is_the_generators_output():
    script = runpy.run_path(str(MISSIONS_DIR / "make_polygon.py"), run_name="make_polygon")  # no __pycache__
    assert script["render"](30) == (MISSIONS_DIR / "swap-polygon-30.toml").read_text()


def test_formation_4_post_with_and_without_connectivity():
    plain, conn = by_name("formation-4-post"), by_name("formation-4-post-connectivity")
    assert plain.mpc.obstacles == conn.mpc.obstacles == (Obstacle((0.5, 0.5), 0.0),)
    assert plain.mpc.connectivity.mode == "none"
    c = conn.mpc.connectivity
    assert (c.mode, c.E, c.k_c) == ("both", 2.25, 1.0)
    assert plain.sim.max_steps == conn.sim.max_steps == 600
    assert plain.agents == conn.agents
    assert [a.start_m for a in plain.agents] == [(0.0, 0.0, 1.0), (1.0, 0.0, 1.0), (1.0, 1.0, 1.0), (0.0, 1.0, 1.0)]
    assert [a.offset_m for a in plain.agents] == [(0.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (1.0, 0.0, 0.0)]


def test_bebop_mission_has_an_anchor_and_the_thesis_graph():
    m = by_name("bebop-3-anchor")
    c = m.mpc.controller
    assert (c.T, c.Hp, c.Hu, c.gamma) == (0.1, 15, 10, 1000.0)
    ab = c.adaptive_beta
    assert (ab.enabled, ab.beta_min, ab.beta_max, ab.e_r) == (True, 20.0, 100.0, 3.0)
    assert c.u_min == (-0.3,) * 3 and c.u_max == (0.3,) * 3
    assert (m.mpc.avoidance.mode, m.mpc.avoidance.D, m.mpc.avoidance.k_d) == ("both", 0.5, 1.0)
    ws = m.mpc.workspace
    assert ws.min_m == (-2.375, -1.5, 0.3) and ws.max_m == (2.375, 1.5, 2.5)
    assert ws.max_m[0] - ws.min_m[0] == 4.75 and ws.max_m[1] - ws.min_m[1] == 3.0
    assert m.mpc.obstacles == (Obstacle((0.5, -0.2), 0.15),)
    assert [a.controlled for a in m.agents] == [True, True, False]
    assert [a.listens_to for a in m.agents] == [("a2", "a3"), ("a1", "a3"), ()]
    assert m.listens_to_indices == ((1, 2), (0, 2), ())
    assert m.sim.neighbor_noise_std_m == 0.0 and m.sim.max_steps == 2000
    for a in m.agents:  # everybody starts inside the room
        assert all(lo < v < hi for lo, v, hi in zip(ws.min_m, a.start_m, ws.max_m))


# --------------------------------------------------------------------------- bad input

BASE = """\
[mission]
name = "t"

[controller]
T = 0.01
Hp = 15
Hu = 10

[avoidance]
D = 0.5

[[obstacles]]
center = [0.5, 0.5]
radius = 0.0

[[agents]]
id = "a1"
start = [0.0, 0.0, 1.0]
offset = [1.0, 1.0, 0.0]

[[agents]]
id = "a2"
start = [2.0, 2.0, 1.0]
offset = [-1.0, -1.0, 0.0]
"""


def write(tmp_path: Path, text: str, name: str = "m.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def edit(old: str, new: str, text: str = BASE) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def test_base_is_valid(tmp_path):
    m = load_mission(write(tmp_path, BASE))
    assert m.ids == ("a1", "a2") and m.fleet == "t" and m.description == ""
    assert m.mpc.controller.Hw == 1  # defaults fill in
    assert m.sim == SimSettings()


BAD = [
    # (case id, text, key named, a word of the message)
    ("unknown top-level table", BASE + "[controler]\nT = 1\n", "controler", "controller"),
    ("unknown key", edit("Hp = 15", "Hp = 15\nHpp = 3"), "controller.Hpp", "'Hp'"),
    # the typo of a required key is named as the typo, not as the key it left missing
    ("misspelt required key", edit("Hp = 15", "Hpp = 15"), "controller.Hpp", "did you mean 'Hp'?"),
    ("misspelt required table", BASE.replace("[controller]", "[controler]"), "controler", "did you mean 'controller'?"),
    ("unknown nested table key", BASE + "[controller.solver]\nmax_iters = 3\n", "controller.solver.max_iters", "max_iter"),
    ("unknown nested table", BASE + "[controller.solvers]\nmax_iter = 3\n", "controller.solvers", "solver"),
    ("key in the wrong table", edit("Hu = 10", "Hu = 10\nD = 0.5"), "controller.D", "[avoidance]"),
    ("unknown agent key", edit('id = "a2"', 'id = "a2"\ncolour = "red"'), "agents[1].colour", "unknown"),
    ("unknown obstacle key", edit("radius = 0.0", "radius = 0.0\nheight = 2.0"), "obstacles[0].height", "unknown"),
    ("missing controller.T", edit("T = 0.01\n", ""), "controller.T", "required"),
    ("missing agents[0].id", edit('id = "a1"\n', ""), "agents[0].id", "required"),
    ("missing start", edit("start = [2.0, 2.0, 1.0]\n", ""), "agents[1].start", "required"),
    ("missing mission table", edit('[mission]\nname = "t"\n', ""), "mission", "required"),
    ("missing controller table", edit("[controller]\nT = 0.01\nHp = 15\nHu = 10\n", ""), "controller", "required"),
    ("missing agents", BASE[: BASE.index("[[agents]]")], "agents", "agents"),
    ("empty agents", "agents = []\n" + BASE[: BASE.index("[[agents]]")], "agents", "at least one"),
    ("float for int", edit("Hp = 15", "Hp = 1.5"), "controller.Hp", "integer"),
    ("integral float for int", edit("Hp = 15", "Hp = 15.0"), "controller.Hp", "integer"),
    ("bool for int", edit("Hp = 15", "Hp = true"), "controller.Hp", "integer"),
    ("bool for float", edit("T = 0.01", "T = true"), "controller.T", "number"),
    ("string for float", edit("T = 0.01", 'T = "0.01"'), "controller.T", "number"),
    ("string for start", edit("start = [0.0, 0.0, 1.0]", 'start = "x"'), "agents[0].start", "3"),
    ("short start", edit("start = [0.0, 0.0, 1.0]", "start = [0.0, 0.0]"), "agents[0].start", "3"),
    ("string in offset", edit("offset = [1.0, 1.0, 0.0]", 'offset = [1.0, "a", 0.0]'), "agents[0].offset", "element 1"),
    ("table for controller", "controller = 5\n" + edit("[controller]\nT = 0.01\nHp = 15\nHu = 10\n", ""), "controller", "table"),
    ("table instead of array", edit("[[obstacles]]", "[obstacles]"), "obstacles", "[[obstacles]]"),
    ("bad choice", edit("Hu = 10", 'Hu = 10\narchitecture = "distribted"'), "controller.architecture", "distributed"),
    ("bool for bool-less", edit('id = "a1"', "id = 1"), "agents[0].id", "string"),
    ("controlled not bool", edit('id = "a1"', 'id = "a1"\ncontrolled = "no"'), "agents[0].controlled", "boolean"),
    ("Hu > Hp", edit("Hu = 10", "Hu = 20"), "controller.Hu", "Hp"),
    ("Hw > Hp", edit("Hu = 10", "Hu = 10\nHw = 16"), "controller.Hw", "Hp"),
    ("D >= E", BASE + '[connectivity]\nmode = "both"\nE = 0.5\n', "connectivity.E", "avoidance.D"),
    ("negative T", edit("T = 0.01", "T = -0.01"), "controller.T", "> 0"),
    ("zero T", edit("T = 0.01", "T = 0"), "controller.T", "> 0"),
    ("infinite T", edit("T = 0.01", "T = inf"), "controller.T", "finite"),
    ("u_min >= u_max", edit("Hu = 10", "Hu = 10\nu_min = 1.0\nu_max = [2.0, 0.5, 2.0]"), "controller.u_max", "u_min"),
    ("beta_max < beta_min", BASE + "[controller.adaptive_beta]\nbeta_min = 50.0\nbeta_max = 10.0\n",
     "controller.adaptive_beta.beta_max", "beta_min"),
    ("negative radius", edit("radius = 0.0", "radius = -0.1"), "obstacles[0].radius", ">= 0"),
    ("nan obstacle", edit("center = [0.5, 0.5]", "center = [nan, 0.5]"), "obstacles[0].center", "finite"),
    ("workspace nan", BASE + "[workspace]\nmin = [nan, 0.0, 0.0]\n", "workspace.min", "element 0"),
    ("workspace empty", BASE + "[workspace]\nmin = [0.0, 0.0, 0.0]\nmax = [1.0, 0.0, 1.0]\n", "workspace.max", "workspace.min"),
    ("noise negative", BASE + "[sim]\nneighbor_noise_std_m = -0.1\n", "sim.neighbor_noise_std_m", ">= 0"),
    ("max_steps zero", BASE + "[sim]\nmax_steps = 0\n", "sim.max_steps", ">= 1"),
    ("seed float", BASE + "[sim]\nseed = 1.5\n", "sim.seed", "integer"),
    ("unknown listens_to id", edit('id = "a1"', 'id = "a1"\nlistens_to = ["a9"]'), "agents[0].listens_to", "a9"),
    ("listens to itself", edit('id = "a1"', 'id = "a1"\nlistens_to = ["a1", "a2"]'), "agents[0].listens_to", "itself"),
    ("a number among the ids", edit('id = "a1"', 'id = "a1"\nlistens_to = [2]'), "agents[0].listens_to", "element 0 is an integer"),
    ("listens twice", edit('id = "a1"', 'id = "a1"\nlistens_to = ["a2", "a2"]'), "agents[0].listens_to", "twice"),
    ("listens_to not ids", edit('id = "a1"', 'id = "a1"\nlistens_to = [2]'), "agents[0].listens_to", "element 0"),
    ("controlled listens to nobody", edit('id = "a1"', 'id = "a1"\nlistens_to = []'), "agents[0].listens_to", "anchor"),
    ("duplicate ids", edit('id = "a2"', 'id = "a1"'), "agents[1].id", "duplicate"),
    ("empty id", edit('id = "a2"', 'id = ""'), "agents[1].id", "characters"),
    ("id with a slash", edit('id = "a2"', 'id = "a/2"'), "agents[1].id", "characters"),
    ("fleet from a bad name", edit('name = "t"', 'name = "my mission"'), "mission.fleet", "fleet"),
    ("empty name", edit('name = "t"', 'name = ""'), "mission.name", "non-empty"),
    ("nan start", edit("start = [0.0, 0.0, 1.0]", "start = [nan, 0.0, 1.0]"), "agents[0].start", "finite"),
    ("inf start", edit("start = [0.0, 0.0, 1.0]", "start = [0.0, -inf, 1.0]"), "agents[0].start", "finite"),
    ("inf offset", edit("offset = [1.0, 1.0, 0.0]", "offset = [1.0, 1.0, inf]"), "agents[0].offset", "finite"),
]


@pytest.mark.parametrize("case, text, key, word", BAD, ids=[c[0] for c in BAD])
def test_bad_input_names_the_file_and_the_key(tmp_path, case, text, key, word):
    path = write(tmp_path, text)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    e = info.value
    assert e.source == str(path) and e.key == key
    assert str(e).startswith(f"{path}: {key}: ")
    assert word in e.message


def test_toml_syntax_error_gives_the_line(tmp_path):
    path = write(tmp_path, edit("Hu = 10", "Hu 10"))
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert str(info.value).startswith(f"{path}: ")
    assert "TOML syntax error at line 7" in str(info.value)


def test_toml_syntax_error_at_the_end(tmp_path):
    path = write(tmp_path, BASE + "x = [1,\n")
    with pytest.raises(MissionError, match="syntax error"):
        load_mission(path)


def test_duplicate_toml_key_is_a_syntax_error(tmp_path):
    path = write(tmp_path, edit("Hu = 10", "Hu = 10\nHu = 9"))
    with pytest.raises(MissionError, match="TOML syntax error"):
        load_mission(path)


def test_missing_file_and_directory(tmp_path):
    missing = tmp_path / "nope.toml"
    with pytest.raises(MissionError) as info:
        load_mission(missing)
    assert str(info.value) == f"{missing}: no such mission file"
    with pytest.raises(MissionError, match="directory"):
        load_mission(tmp_path)


def test_not_utf8(tmp_path):
    p = tmp_path / "bin.toml"
    p.write_bytes(b'[mission]\nname = "\xff"\n')
    with pytest.raises(MissionError, match="UTF-8"):
        load_mission(p)


def test_types_are_converted(tmp_path):
    text = edit("T = 0.01", "T = 1")  # an int where a float is expected
    text = edit("Hu = 10", "Hu = 10\nu_min = -2\nu_max = [1, 2, 3]", text)
    text = edit("start = [0.0, 0.0, 1.0]", "start = [0, 0, 1]", text)
    m = load_mission(write(tmp_path, text))
    c = m.mpc.controller
    assert c.T == 1.0 and type(c.T) is float
    assert c.u_min == (-2.0, -2.0, -2.0) and c.u_max == (1.0, 2.0, 3.0)
    assert all(type(v) is float for v in (*c.u_min, *c.u_max, *m.agents[0].start_m))


def test_anchor_may_listen_to_nobody_and_workspace_accepts_inf(tmp_path):
    text = edit('id = "a1"', 'id = "a1"\nlistens_to = []\ncontrolled = false')
    text += "[workspace]\nmin = [-inf, -3.0, 0.3]\nmax = [inf, 3.0, inf]\n"
    m = load_mission(write(tmp_path, text))
    assert m.agents[0] == AgentSpec("a1", (0.0, 0.0, 1.0), (1.0, 1.0, 0.0), (), controlled=False)
    assert m.agents[1].listens_to == ("a1",)
    assert m.mpc.workspace.min_m == (-math.inf, -3.0, 0.3)
    d = mission_to_dict(m)
    assert d["workspace"] == {"min": ["-inf", -3.0, 0.3], "max": ["inf", 3.0, "inf"]}
    assert parse_mission(json.loads(json.dumps(d, allow_nan=False))) == Mission(**{**m.__dict__, "source": "<memory>"})


def test_single_agent_mission(tmp_path):
    text = BASE[: BASE.index('[[agents]]\nid = "a2"')]
    m = load_mission(write(tmp_path, text))
    assert m.agents[0].listens_to == ()


def test_mission_error_is_a_value_error_and_pickles():
    e = MissionError("f.toml", "controller.Hu", "must be <= Hp")
    assert isinstance(e, ValueError)
    assert str(e) == "f.toml: controller.Hu: must be <= Hp"
    back = pickle.loads(pickle.dumps(e))
    assert (back.source, back.key, back.message, str(back)) == (e.source, e.key, e.message, str(e))


def test_parse_mission_rejects_non_tables():
    for data in (None, [], "x", 3):
        with pytest.raises(MissionError):
            parse_mission(data, "mem")


def test_mission_to_dict_covers_every_known_key():
    m = by_name("bebop-3-anchor")
    with_faults = [f'faults.{t}=[{{{e}}}]' for t, e in (("partitions", 'a="a1", b="a2"'), ("clock_offsets", 'agent="a1"'),
                                                         ("driver_dropouts", 'agent="a1"'), ("crashes", 'agent="a1"'))]
    offsets = ",".join("[" + ",".join(repr(x) for x in a.offset_m) + "]" for a in m.agents)
    with_faults += ["path.waypoints=[[0.0,0.0,1.0]]", f"path.formations=[{{at_s=1.0, offsets=[{offsets}]}}]"]
    d = mission_to_dict(parse_mission(apply_overrides(mission_to_dict(m), with_faults, m.source), m.source))
    found = []

    def walk(node, prefix):
        for k, v in node.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            elif isinstance(v, list) and v and isinstance(v[0], dict):
                walk(v[0], f"{prefix}{k}[].")
            else:
                found.append(prefix + k)

    walk(d, "")
    # every key, but a horizon is written in one form: in steps here (Hp, Hu), as the file gives it
    assert sorted(found) == sorted(set(known_keys()) - {"controller.horizon_s", "controller.control_horizon_s"})


# --------------------------------------------------------------------------- overrides


@pytest.mark.parametrize(
    "path, arch, mode",
    list(itertools.product(SWAPS, ("decentralized", "distributed"), ("hard", "soft", "both"))),
    ids=lambda v: v.stem if isinstance(v, Path) else v,
)
def test_monte_carlo_overrides_work_on_every_swap_mission(path, arch, mode):
    m = load_mission(path, [f"controller.architecture={arch}", f"avoidance.mode={mode}"])
    assert m.mpc.controller.architecture == arch
    assert m.mpc.avoidance.mode == mode
    assert m.mpc.controller.Hp == 15  # the rest is untouched


def test_override_values_are_toml_or_bare_strings(tmp_path):
    path = write(tmp_path, BASE)
    m = load_mission(
        path,
        [
            "controller.Hp = 20",
            "controller.u_max=[1, 2, 3]",
            "controller.gamma=1e-3",
            "controller.adaptive_beta.enabled=true",  # creates the table
            "connectivity.mode=soft",  # creates the table
            "connectivity.E=3",  # the offsets are 2.83 m apart: the default 2.25 would refuse the formation
            "mission.description=a bare string with spaces",
            'mission.fleet="quoted"',
            "agents.0.controlled=false",
            "agents[1].start=[3, 3, 1]",
            "obstacles.0.radius=0.2",  # 0.25 would put a1's start (0.707 m from the axis) within avoidance.D of the post
            "workspace.max=[inf, inf, 3.0]",
            "sim.seed=7",
        ],
    )
    c = m.mpc.controller
    assert c.Hp == 20 and c.u_max == (1.0, 2.0, 3.0) and c.gamma == 1e-3 and c.adaptive_beta.enabled
    assert m.mpc.connectivity.mode == "soft"
    assert m.description == "a bare string with spaces" and m.fleet == "quoted"
    assert not m.agents[0].controlled and m.agents[1].start_m == (3.0, 3.0, 1.0)
    assert m.mpc.obstacles[0].radius_m == 0.2
    assert m.mpc.workspace.max_m == (math.inf, math.inf, 3.0)
    assert m.sim.seed == 7
    assert load_mission(path, ["obstacles=[]"]).mpc.obstacles == ()


def test_overrides_do_not_modify_the_input():
    data = tomllib.loads(BASE)
    before = copy.deepcopy(data)
    out = apply_overrides(data, ["controller.Hp=3", "agents.0.id=x", "sim.seed=2"], "mem")
    assert data == before
    assert out["controller"]["Hp"] == 3 and out["agents"][0]["id"] == "x" and out["sim"] == {"seed": 2}


@pytest.mark.parametrize(
    "override, key",
    [
        ("controller.Hpp=3", "controller.Hpp"),
        ("controler.T=1", "controler.T"),
        ("controller.solver.maxiter=3", "controller.solver.maxiter"),
        ("agents.0.colour=red", "agents.0.colour"),
        ("controller.T.x=1", "controller.T.x"),
        ("agents.controlled=false", "agents.controlled"),
        ("nonsense=1", "nonsense"),
    ],
)
def test_override_of_an_unknown_key_names_it(tmp_path, override, key):
    path = write(tmp_path, BASE)
    with pytest.raises(MissionError) as info:
        load_mission(path, [override])
    assert info.value.key == key
    assert str(info.value).startswith(f"{path}: {key}: ")
    assert str(info.value).count(repr(override)) == 1  # quoted once: not "(set by override ...)" after it too


def test_override_of_a_missing_entry_or_malformed(tmp_path):
    path = write(tmp_path, BASE)
    with pytest.raises(MissionError, match="no entry 5"):
        load_mission(path, ["agents.5.controlled=false"])
    with pytest.raises(MissionError, match="dotted.key=value"):
        load_mission(path, ["controller.Hp"])
    with pytest.raises(MissionError, match="dotted.key=value"):
        load_mission(path, ["=3"])


@pytest.mark.parametrize("path", SWAPS, ids=lambda p: p.name)
def test_bad_value_through_an_override_names_the_key(path):
    with pytest.raises(MissionError) as info:
        load_mission(path, ["controller.Hp=0"])
    assert info.value.key == "controller.Hp"
    assert str(info.value).startswith(f"{path}: controller.Hp: ")
    assert "controller.Hp=0" in str(info.value)
    with pytest.raises(MissionError) as info:
        load_mission(path, ["controller.architecture=centralized"])
    assert info.value.key == "controller.architecture"


# --------------------------------------------------------------------------- documentation


def test_docs_describe_every_key_and_their_example_loads(tmp_path):
    """The reference page, with its key tables expanded as the docs build does, has a row
    for every key under its table's heading; its example loads."""
    from agentd.config.reference import MARKER, expand_markers

    raw = DOC.read_text()
    assert MARKER.search(raw), "the page's key tables come from the declarations (<!-- keys: TABLE -->)"
    doc = expand_markers("mission", raw)
    for dotted in known_keys():
        table, _, leaf = dotted.rpartition(".")
        name = f"`[[{table[:-2]}]]`" if table.endswith("[]") else f"`[{table}]`"
        heading = re.search(rf"^#+ {re.escape(name)}$", doc, re.M)
        assert heading, name
        section = doc[heading.end() :]
        section = section[: section.find("\n#")]
        assert f"| `{leaf}` |" in section, dotted
    example = doc[doc.index("## Example") :]
    toml_text = example[example.index("```toml") + len("```toml") : example.rindex("```")]
    m = load_mission(write(tmp_path, toml_text))
    assert not m.agents[3].controlled and m.agents[2].listens_to == ("a2", "a4")


# --------------------------------------------------------------------------- robustness

RAW = {p.stem: tomllib.loads(p.read_text()) for p in MISSIONS if p.stem != "swap-polygon-30"}
INTERESTING = [
    "a1", "a2", "a3", "", "inf", "-inf", "both", "none", "distributed", "decentralized",
    "predefined_path", "constant_input", "tangent", "per_step", "neighbors",
]
scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(min_value=-3, max_value=20)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.floats(min_value=-3, max_value=3)
    | st.text(max_size=6)
    | st.sampled_from(INTERESTING)
)
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6) | st.sampled_from(known_keys()), inner, max_size=3),
    max_leaves=8,
)


def _paths(node, prefix=()):
    """Every (container, key) location in a nested dict/list."""
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        yield prefix + (k,)
        yield from _paths(v, prefix + (k,))


def _get(node, path):
    for k in path:
        node = node[k]
    return node


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=st.sampled_from(sorted(RAW)), data=st.data())
def test_random_mutations_give_a_mission_or_a_mission_error(name, data):
    d = copy.deepcopy(RAW[name])
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        paths = list(_paths(d))
        if not paths:
            break
        path = data.draw(st.sampled_from(paths), label="path")
        parent, key = _get(d, path[:-1]), path[-1]
        action = data.draw(st.sampled_from(["drop", "replace", "replace", "add"]), label="action")
        if action == "drop":
            del parent[key]
        elif action == "replace":
            parent[key] = data.draw(values, label="value")
        else:
            target = _get(d, path)
            if isinstance(target, dict):
                target[data.draw(st.text(max_size=6) | st.sampled_from(known_keys()), label="new key")] = data.draw(values)
            elif isinstance(target, list):
                target.append(data.draw(values, label="new element"))
    try:
        m = parse_mission(d, "fuzz.toml")
    except MissionError as e:
        assert str(e).startswith("fuzz.toml")
        return
    # whatever loads is consistent: strict JSON and the same mission again
    again = parse_mission(json.loads(json.dumps(mission_to_dict(m), allow_nan=False)), "fuzz.toml")
    assert again == m


override_keys = st.sampled_from(known_keys()).map(lambda k: k.replace("[]", ".0")) | st.text(max_size=12)
override_values = st.sampled_from(["0", "-1", "1.5", "true", "[1, 2]", "[1, 2, 3]", "inf", "nan", '"x"', "x", "", "{a=1}", "[[1]]"])


@settings(max_examples=200, deadline=None)
@given(ovs=st.lists(st.tuples(override_keys, override_values).map("=".join), max_size=3))
def test_random_overrides_give_a_mission_or_a_mission_error(ovs):
    try:
        parse_mission(RAW["bebop-3-anchor"], "fuzz.toml", ovs)
    except MissionError as e:
        assert str(e).startswith("fuzz.toml")


def test_an_id_with_a_trailing_newline_is_rejected():
    data = {
        "mission": {"name": "x"},
        "controller": {"T": 0.1, "Hp": 5, "Hu": 3},
        "agents": [{"id": "a1\n", "start": [0, 0, 1], "offset": [0, 0, 0]}],
    }
    with pytest.raises(MissionError, match=r"agents\[0\]\.id"):
        parse_mission(data, "<memory>")


# --------------------------------------------------------------------------- found by tests/test_fuzz.py


@pytest.mark.parametrize("value, word", [
    ("9" * 5000, "TOML value out of range"),  # tomllib's int() raises a plain ValueError
    ("[" * 3000 + "1" + "]" * 3000, "nested too deeply"),  # tomllib recurses once per level
])
def test_what_tomllib_raises_besides_syntax_errors_is_a_mission_error(tmp_path, value, word):
    path = write(tmp_path, edit("T = 0.01", f"T = {value}"))
    with pytest.raises(MissionError, match=word) as e:
        load_mission(path)
    assert e.value.source == str(path) and e.value.key == ""


def test_an_integer_beyond_64_bits_is_refused_by_its_key(tmp_path):
    # a hex literal has no digit limit in tomllib, and str() of it fails beyond 4300 digits
    path = write(tmp_path, edit("Hp = 15", "Hp = 0x" + "f" * 4000))
    with pytest.raises(MissionError, match=r"controller\.Hp: expected an integer in 64-bit range, found integer <4817-digit integer>"):
        load_mission(path)
    with pytest.raises(MissionError, match=r"controller\.T: .*<4817-digit integer>"):
        load_mission(write(tmp_path, edit("T = 0.01", "T = 0x" + "f" * 4000)))
    with pytest.raises(MissionError, match=r"sim\.seed: expected an integer in 64-bit range"):
        load_mission(write(tmp_path, BASE + "[sim]\nseed = 18446744073709551616\n"))
    assert load_mission(write(tmp_path, BASE + "[sim]\nseed = 9223372036854775807\n")).sim.seed == 2**63 - 1


def test_override_values_that_tomllib_cannot_read_are_bare_strings(tmp_path):
    path = write(tmp_path, BASE)
    for value in ("9" * 5000, "[" * 2000):
        with pytest.raises(MissionError, match=r"controller\.T: expected a number, found string") as e:
            load_mission(path, [f"controller.T={value}"])
        assert e.value.source == str(path)


def test_an_empty_override_and_an_empty_key_are_named(tmp_path):
    path = write(tmp_path, BASE)
    with pytest.raises(MissionError, match=r"override '': expected dotted.key=value"):
        load_mission(path, [""])
    with pytest.raises(MissionError) as e:
        load_mission(write(tmp_path, BASE + '[""]\nx = 1\n'))
    assert e.value.key == '""' and str(e.value).startswith(f'{path}: "": unknown table')


def test_weights_from_the_convergence_time_survive_the_resolved_file_and_retime():
    """A mission without beta and gamma: the controller solves them per tick (for each
    agent's consensus share), so the resolved file writes them as the mission gave them
    and `agentd retime` changes only T (it used to write gamma, which made beta 1)."""
    raw = {"mission": {"name": "bare"}, "controller": {"T": 0.1, "Hp": 15, "Hu": 10},
           "agents": [{"id": "a1", "start": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]},
                      {"id": "a2", "start": [2.0, 0.0, 1.0], "offset": [1.0, 0.0, 0.0]}]}
    m = parse_mission(raw)
    assert m.mpc.controller.weights_tau_s == m.mpc.controller.convergence_time_s == 0.5
    d = mission_to_dict(m)
    assert d["controller"]["beta"] == d["controller"]["gamma"] == 0.0
    assert parse_mission(json.loads(json.dumps(d, allow_nan=False))).mpc == m.mpc
    assert retime_overrides(m, 0.02) == ["controller.T=0.02"]
    tuned = parse_mission({**raw, "controller": {**raw["controller"], "beta": 300.0, "gamma": 0.9}})
    assert tuned.mpc.controller.weights_tau_s == 0.0
    assert "controller.gamma=0.036" in retime_overrides(tuned, 0.02)


# --------------------------------------------------------------------------- horizons in seconds


def _two_agents(**controller):
    return {"mission": {"name": "h"}, "controller": {"T": 0.1, **controller},
            "agents": [{"id": "a", "start": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]},
                       {"id": "b", "start": [2.0, 0.0, 1.0], "offset": [1.0, 0.0, 0.0]}]}


def test_horizons_in_seconds_keep_their_length_on_another_clock():
    """horizon_s and control_horizon_s instead of Hp and Hu: the steps follow from T (the
    nearest, halves up), so --set controller.T keeps the horizons' length in seconds; the
    resolved mission writes the form the file gave and reads back equal; retime of a mission
    with its own beta and gamma, which keeps every tick's problem, keeps the steps."""
    d = _two_agents(horizon_s=1.5, control_horizon_s=1.0)
    for T, steps in ((0.1, (15, 10)), (0.05, (30, 20)), (0.2, (8, 5)), (0.01, (150, 100))):
        m = parse_mission(apply_overrides(d, [f"controller.T={T}"], "h.toml"), "h.toml")
        assert (m.mpc.controller.Hp, m.mpc.controller.Hu) == steps, T
        back = mission_to_dict(m)
        assert "Hp" not in back["controller"] and back["controller"]["horizon_s"] == 1.5
        assert parse_mission(back, "h.toml") == m
    tuned = _two_agents(horizon_s=1.5, control_horizon_s=1.0, beta=300.0, gamma=0.9)
    m = parse_mission(tuned, "h.toml")
    re = parse_mission(apply_overrides(tuned, retime_overrides(m, 0.05), "h.toml"), "h.toml")
    assert (re.mpc.controller.T, re.mpc.controller.Hp, re.mpc.controller.Hu) == (0.05, 15, 10)
    # the shipped moving missions give theirs in seconds
    hexagon = load_mission(MISSIONS_DIR / "hexagon-6-path.toml", overrides=["controller.T=0.05"])
    assert (hexagon.mpc.controller.Hp, hexagon.mpc.controller.Hu) == (30, 20)


@pytest.mark.parametrize("controller, where, words", [
    ({"Hp": 15, "horizon_s": 1.5, "Hu": 10}, "controller.Hp", "give either Hp or horizon_s, not both"),
    ({"Hp": 15, "Hu": 10, "control_horizon_s": 1.0}, "controller.Hu", "give either Hu or control_horizon_s, not both"),
    ({"Hu": 10}, "controller.Hp", "required key is missing; expected an integer (or horizon_s)"),
    ({"horizon_s": 0.04, "Hu": 1}, "controller.horizon_s", "0.04 s at T = 0.1 s is 0 steps; expected 1 to 100000"),
    ({"horizon_s": 1.0, "control_horizon_s": 1.5}, "controller.Hu", "must be <= Hp (10); got 15"),
])
def test_a_horizon_given_twice_missing_or_too_short_is_refused_naming_the_key(controller, where, words):
    with pytest.raises(MissionError) as e:
        parse_mission(_two_agents(**controller), "h.toml")
    assert str(e.value) == f"h.toml: {where}: {words}"
