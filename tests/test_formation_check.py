"""The pre-flight formation check of the mission loader (issue 13, "Bad input").

A mission whose formation cannot be flown safely fails in :func:`agentd.config.mission.load_mission`
with one :class:`MissionError` line naming the file, the agents and the distance: offsets
closer than avoidance.D (x-y), a required edge longer than connectivity.E (3-D), a slot
(formation centre + offset) within D of a post's surface or outside the workspace, starts
closer than D or within D of a post. Limits are inclusive: exactly D apart is allowed.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from agentd.config.mission import MissionError, load_mission

ROOT = Path(__file__).resolve().parent.parent
MISSIONS = sorted((ROOT / "deploy" / "missions").glob("*.toml"))


def mission_text(agents, *, D=0.5, obstacles=(), workspace=None, connectivity=None, reference=None) -> str:
    """A mission file: ``agents`` as (id, start, offset[, listens_to[, controlled]]) tuples."""
    out = ['[mission]\nname = "fc"\n', "[controller]\nT = 0.01\nHp = 15\nHu = 10"]
    if reference:
        out.append(f'reference = "{reference}"')
    out.append(f"\n[avoidance]\nD = {D}\n")
    if connectivity:
        mode, E = connectivity
        out.append(f'[connectivity]\nmode = "{mode}"\nE = {E}\n')
    if workspace:
        lo, hi = workspace
        out.append(f"[workspace]\nmin = {json.dumps(lo)}\nmax = {json.dumps(hi)}\n")
    for center, radius in obstacles:
        out.append(f"[[obstacles]]\ncenter = {json.dumps(center)}\nradius = {radius}\n")
    for a in agents:
        aid, start, offset = a[:3]
        out.append(f'[[agents]]\nid = "{aid}"\nstart = {json.dumps(start)}\noffset = {json.dumps(offset)}')
        if len(a) > 3 and a[3] is not None:
            out.append(f"listens_to = {json.dumps(a[3])}")
        if len(a) > 4:
            out.append(f"controlled = {'true' if a[4] else 'false'}")
        out.append("")
    return "\n".join(out) + "\n"


def write(tmp_path: Path, text: str, name: str = "fc.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def refused(tmp_path: Path, text: str, overrides=()) -> MissionError:
    path = write(tmp_path, text)
    with pytest.raises(MissionError) as info:
        load_mission(path, overrides)
    e = info.value
    assert e.source == str(path) and str(e).startswith(f"{path}: {e.key}: ")
    assert "\n" not in str(e)
    return e


# Two agents, centre (0, 0, 1): z1 = (0, -3, 1), z2 = (0, 3, 1); slots (-1, 0, 1) and (1, 0, 1).
PAIR = [("a1", [-1.0, -3.0, 1.0], [-1.0, 0.0, 0.0]), ("a2", [1.0, 3.0, 1.0], [1.0, 0.0, 0.0])]


def test_every_shipped_mission_still_loads():
    assert MISSIONS
    for path in MISSIONS:
        load_mission(path)


# --------------------------------------------------------------------------- offsets


def test_offsets_closer_than_D_are_refused_naming_file_agents_and_distance(tmp_path):
    agents = [("a1", [0, 0, 1], [0, 0, 0]), ("a2", [3, 0, 1], [3, 0, 0]), ("a3", [0.42, 3, 1], [0.42, 0, 0])]
    path = write(tmp_path, mission_text(agents))
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert str(info.value) == (f"{path}: agents[2].offset: agents a1 and a3: formation offsets 0.42 m apart (x-y), "
                               "closer than avoidance.D = 0.5 m")
    assert info.value.key == "agents[2].offset"


def test_offsets_are_compared_in_x_y_only(tmp_path):
    # 1 m apart in 3-D, 0.3 m horizontally: one flies right above the other, which avoidance does not allow
    agents = [("a1", [0, 0, 1], [0, 0, 0]), ("a2", [3, 0, 1], [0.3, 0, 0.95])]
    e = refused(tmp_path, mission_text(agents))
    assert "agents a1 and a2: formation offsets 0.3 m apart (x-y)" in str(e)


def test_many_close_pairs_name_a_few_then_count_the_rest(tmp_path):
    agents = [(f"a{i}", [3.0 * i, 5.0, 1.0], [0.1 * i, 0.0, 0.0]) for i in range(1, 6)]  # 10 pairs, all < 0.5 m
    e = refused(tmp_path, mission_text(agents))
    assert e.key == "agents[1].offset"
    assert e.message == ("agents a1 and a2: formation offsets 0.1 m apart (x-y), closer than avoidance.D = 0.5 m; "
                         "also a1 and a3 (0.2 m), a1 and a4 (0.3 m) and 7 more pairs")


@pytest.mark.parametrize("b", [[0.5, 0.0, 0.0], [0.3, 0.4, 0.0], [0.4, 0.6, 0.0]], ids=["x", "diagonal", "decimal"])
def test_offsets_exactly_D_apart_are_accepted(tmp_path, b):
    a = [0.0, 0.0, 0.0] if b != [0.4, 0.6, 0.0] else [0.1, 0.2, 0.0]  # (0.1, 0.2)-(0.4, 0.6): 0.5 up to rounding
    agents = [("a1", [0, 0, 1], a), ("a2", [3, 0, 1], b)]
    load_mission(write(tmp_path, mission_text(agents)))


def test_a_distance_just_under_D_is_not_printed_as_D(tmp_path):
    agents = [("a1", [0, 0, 1], [0, 0, 0]), ("a2", [3, 0, 1], [0.4999, 0, 0])]
    e = refused(tmp_path, mission_text(agents))
    assert "formation offsets 0.4999 m apart" in str(e)


def test_an_override_that_makes_the_formation_unsafe_is_named(tmp_path):
    path = write(tmp_path, mission_text(PAIR))
    load_mission(path)
    with pytest.raises(MissionError) as info:
        load_mission(path, ["avoidance.D=2.5"])
    assert str(info.value) == (f"{path}: agents[1].offset: agents a1 and a2: formation offsets 2 m apart (x-y), "
                               "closer than avoidance.D = 2.5 m (set by override 'avoidance.D=2.5')")


# --------------------------------------------------------------------------- connectivity


def test_E_smaller_than_a_required_edge_is_refused(tmp_path):
    agents = [("a1", [0, 0, 1], [1, 1, 0]), ("a2", [2, 2, 1], [-1, -1, 0])]  # 2.83 m apart, E = 2.25
    e = refused(tmp_path, mission_text(agents, connectivity=("soft", 2.25)))
    assert e.key == "agents[0].listens_to"
    assert e.message == ("agents a1 and a2: formation offsets 2.828 m apart, farther than connectivity.E = 2.25 m, "
                         "but a1 listens to a2 and connectivity (connectivity.mode = 'soft') keeps them within E")
    load_mission(write(tmp_path, mission_text(agents)))  # connectivity off (the default): no such limit
    load_mission(write(tmp_path, mission_text(agents, connectivity=("hard", 2.9))))


def test_connectivity_is_3d_and_only_between_agents_that_listen(tmp_path):
    # x-y 2 m but 3-D 2.5 m apart
    agents = [("a1", [0, 0, 1], [0, 0, 0]), ("a2", [2, 2, 1], [2, 0, 1.5])]
    e = refused(tmp_path, mission_text(agents, connectivity=("both", 2.25)))
    assert "agents a1 and a2: formation offsets 2.5 m apart, farther than connectivity.E = 2.25 m" in str(e)
    # a chain a1 - a2 - a3: the ends are 4 m apart but nobody keeps them within E
    chain = [("a1", [0, 0, 1], [0, 0, 0], ["a2"]), ("a2", [2, 3, 1], [2, 0, 0], ["a1", "a3"]),
             ("a3", [4, 0, 1], [4, 0, 0], ["a2"])]
    load_mission(write(tmp_path, mission_text(chain, connectivity=("both", 2.25))))


def test_an_edge_exactly_E_long_is_accepted(tmp_path):
    agents = [("a1", [0, 0, 1], [0, 0, 0]), ("a2", [3, 3, 1], [1.2, 1.6, 0])]  # 2 m
    load_mission(write(tmp_path, mission_text(agents, connectivity=("both", 2.0))))


def test_an_anchor_keeps_nobody_but_whoever_listens_to_it_does(tmp_path):
    # a3, an anchor, "listens" to a1 (4 m away); nobody that runs a controller keeps that edge
    agents = [("a1", [0, 0, 1], [-2, 0, 0], ["a2"]), ("a2", [2, 3, 1], [0, 0, 0], ["a1", "a3"]),
              ("a3", [2, 0, 1], [2, 0, 0], ["a1"], False)]
    load_mission(write(tmp_path, mission_text(agents, connectivity=("both", 2.25))))
    agents[0] = ("a1", [0, 0, 1], [-2, 0, 0], ["a2", "a3"])  # now a1 keeps a3 within E
    e = refused(tmp_path, mission_text(agents, connectivity=("both", 2.25)))
    assert e.key == "agents[0].listens_to" and "agents a1 and a3: formation offsets 4 m apart" in e.message


# --------------------------------------------------------------------------- slots: posts and workspace


def test_a_slot_at_a_post_is_refused_and_says_the_centre_is_expected(tmp_path):
    path = write(tmp_path, mission_text(PAIR, obstacles=[([1.2, 0.0], 0.1)]))
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert str(info.value) == (
        f"{path}: agents[1].offset: agent a2: its formation slot (1, 0, 1) (= the expected formation centre "
        "(mean of start - offset) (0, 0, 1) + offset) is 0.2 m (x-y) from the axis of post obstacles[0] at "
        "(obstacles[0].center[0], obstacles[0].center[1]) = (1.2, 0), closer than obstacles[0].radius + avoidance.D = 0.1 + 0.5 m"
    )


def test_a_slot_exactly_D_from_a_post_surface_is_accepted(tmp_path):
    load_mission(write(tmp_path, mission_text(PAIR, obstacles=[([1.6, 0.0], 0.1)])))
    load_mission(write(tmp_path, mission_text(PAIR, obstacles=[([0.0, 0.0], 0.5)])))  # a post inside the ring


def test_with_an_anchor_the_anchor_fixes_the_centre(tmp_path):
    agents = [*PAIR, ("a3", [5.0, 5.0, 1.0], [0.0, 0.0, 0.0], [], False)]
    path = write(tmp_path, mission_text(agents, obstacles=[([4.0, 5.3], 0.1)]))
    with pytest.raises(MissionError) as info:
        load_mission(path)
    e = info.value
    assert e.key == "agents[0].offset"
    assert e.message.startswith("agent a1: its formation slot (4, 5, 1) (= the formation centre fixed by anchor a3 "
                                "(start - offset) (5, 5, 1) + offset) is 0.3 m (x-y) from the axis of post obstacles[0]")
    assert "expected" not in e.message
    # without the anchor the (expected) centre is elsewhere: no problem there
    load_mission(write(tmp_path, mission_text(PAIR, obstacles=[([4.0, 5.3], 0.1)]), "plain.toml"))


def test_with_a_predefined_path_its_final_point_is_the_centre(tmp_path):
    # a3 follows a1 and nobody follows a3: the path ends at the mean of z1 and z2, (0, 0, 1),
    # not at the mean of every z (10/3, -2/3, 1); a3's slot is then (0, 2), 0.2 m from the post
    agents = [("a1", [-1.0, -3.0, 1.0], [-1.0, 0.0, 0.0], ["a2"]), ("a2", [1.0, 3.0, 1.0], [1.0, 0.0, 0.0], ["a1"]),
              ("a3", [10.0, 0.0, 1.0], [0.0, 2.0, 0.0], ["a1"])]
    text = mission_text(agents, obstacles=[([0.0, 2.2], 0.0)])
    load_mission(write(tmp_path, text))  # local consensus: the expected centre puts a3 elsewhere
    e = refused(tmp_path, text, ["controller.reference=predefined_path"])
    assert e.key == "agents[2].offset"
    assert e.message.startswith("agent a3: its formation slot (0, 2, 1) (= the final point of its predefined path "
                                "(controller.reference = 'predefined_path') (0, 0, 1) + offset) is 0.2 m (x-y) from "
                                "the axis of post obstacles[0]")
    assert e.message.endswith(" (set by override 'controller.reference=predefined_path')")


def test_a_slot_outside_the_workspace_is_refused_naming_the_side(tmp_path):
    agents = [("a1", [-1.0, -3.0, 1.0], [-2.0, 0.0, 0.0]), ("a2", [1.0, 3.0, 1.0], [2.0, 0.0, 0.0])]  # slots x = -2, 2
    ws = ([-1.5, -4.0, 0.0], [1.5, 4.0, 3.0])
    e = refused(tmp_path, mission_text(agents, workspace=ws))
    assert e.key == "agents[0].offset"
    assert e.message == ("agent a1: its formation slot (-2, 0, 1) (= the expected formation centre (mean of start - offset) "
                         "(0, 0, 1) + offset) is outside the workspace: x = -2 m is 0.5 m below workspace.min[0] = -1.5 m; "
                         "also a2 (x = 2 m)")
    load_mission(write(tmp_path, mission_text(agents, workspace=([-2.0, -4.0, 0.0], [2.0, 4.0, 3.0]))))  # on the wall: inside


def test_a_slot_above_the_ceiling_is_refused(tmp_path):
    agents = [("a1", [-1.0, -3.0, 1.0], [-1.0, 0.0, 0.0]), ("a2", [1.0, 3.0, 1.0], [1.0, 0.0, 1.5])]
    # centre z = mean of (1, -0.5) = 0.25: a2's slot is at z = 1.75
    e = refused(tmp_path, mission_text(agents, workspace=(["-inf", "-inf", 0.0], ["inf", "inf", 1.5])))
    assert e.key == "agents[1].offset" and "z = 1.75 m is 0.25 m beyond workspace.max[2] = 1.5 m" in e.message


# --------------------------------------------------------------------------- starts


def test_starts_closer_than_D_are_refused(tmp_path):
    agents = [("a1", [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]), ("a2", [0.3, 0.0, 2.0], [1.0, 0.0, 0.0])]
    e = refused(tmp_path, mission_text(agents))
    assert e.key == "agents[1].start"
    assert e.message == ("agents a1 and a2: starts 0.3 m apart (x-y), closer than avoidance.D = 0.5 m, "
                         "so the mission would start in violation")
    agents[1] = ("a2", [0.5, 0.0, 2.0], [1.0, 0.0, 0.0])
    load_mission(write(tmp_path, mission_text(agents)))  # exactly D apart


def test_a_start_at_a_post_is_refused(tmp_path):
    e = refused(tmp_path, mission_text(PAIR, obstacles=[([1.0, 2.5], 0.2)]))
    assert e.key == "agents[1].start"
    assert e.message == ("agent a2: its start (1, 3, 1) is 0.5 m (x-y) from the axis of post obstacles[0] at "
                         "(obstacles[0].center[0], obstacles[0].center[1]) = (1, 2.5), closer than "
                         "obstacles[0].radius + avoidance.D = 0.2 + 0.5 m, so the mission would start in violation")
    load_mission(write(tmp_path, mission_text(PAIR, obstacles=[([1.0, 2.3], 0.2)])))  # exactly D from the surface


# --------------------------------------------------------------------------- the command line


def _agentd(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "agentd.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)


@pytest.mark.parametrize("command", ["sim", "launch"])
def test_the_cli_refuses_before_anything_runs_with_one_line_and_exit_2(tmp_path, command):
    agents = [("a1", [0, 0, 1], [0, 0, 0]), ("a2", [3, 0, 1], [3, 0, 0]), ("a3", [0.42, 3, 1], [0.42, 0, 0])]
    path = write(tmp_path, mission_text(agents))
    proc = _agentd(command, path, *(["--quiet"] if command == "sim" else ["--quiet", "--workdir", tmp_path / "w"]))
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.splitlines() == [
        f"agentd {command}: error: {path}: agents[2].offset: agents a1 and a3: formation offsets 0.42 m apart (x-y), "
        "closer than avoidance.D = 0.5 m"
    ]
    assert proc.stdout == ""
    assert not (tmp_path / "w").exists()
