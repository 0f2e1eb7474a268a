"""The mission generator (sim/batch/scenarios.py, `agentd scenarios`), the generalization
benchmark's smoke run (sim/batch/generalization.py) and ORCA's guarantee (sim/batch/orca.py)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from agentd.cli import main as agentd_main
from agentd.control.settings import AvoidanceSettings
from agentd.config.mission import load_mission, parse_mission
from sim.batch.scenarios import FAMILIES, MIN_STEPS, generate, goals_of, write_scenarios

ROOT = Path(__file__).resolve().parent.parent
D = AvoidanceSettings().D


def _pairwise_min(p: np.ndarray) -> float:
    d = np.linalg.norm(p[:, None, :2] - p[None, :, :2], axis=-1)
    d[np.diag_indices(len(p))] = np.inf
    return float(d.min())


@pytest.mark.parametrize("family", FAMILIES)
def test_generator_is_deterministic_per_seed(family):
    a, b = generate(family, 7, 3), generate(family, 7, 3)
    assert a.toml() == b.toml()
    assert generate(family, 7, 4).toml() != a.toml()
    assert generate(family, 8, 3).toml() != a.toml()


def test_every_family_loads_and_keeps_its_guarantees(tmp_path):
    ns, seeds = (2, 4, 7, 12, 30), (0, 1, 2)
    paths = write_scenarios(FAMILIES, ns, seeds, tmp_path)
    assert len(paths) == len(FAMILIES) * len(ns) * len(seeds)
    for p in paths:
        family, n, seed = p.stem.rsplit("-n", 1)[0], int(p.stem.rsplit("-n", 1)[1].split("-s")[0]), int(p.stem.rsplit("-s", 1)[1])
        raw = tomllib.loads(p.read_text())
        # only what a new user writes: no avoidance or controller tuning
        assert set(raw) <= {"mission", "controller", "obstacles", "sim", "agents"}, p
        assert raw["mission"] == {"name": p.stem}
        assert raw["controller"] == {"T": 0.1, "horizon_s": 1.5, "control_horizon_s": 1.0}
        assert set(raw["sim"]) == {"max_steps", "seed"} and raw["sim"]["seed"] == seed
        assert all(set(a) == {"id", "start", "offset"} for a in raw["agents"])
        assert all(set(o) == {"center", "radius"} for o in raw.get("obstacles", []))
        m = load_mission(p)
        assert len(m.agents) == n
        starts = np.array([a.start_m for a in m.agents])
        goals = goals_of(m)
        assert np.all(starts[:, 2] == 1.0) and np.allclose(goals[:, 2], 1.0)
        assert _pairwise_min(starts) >= 1.0 - 1e-9, p
        assert _pairwise_min(goals) >= 0.8 - 1e-3, p  # offsets are rounded to 0.1 mm
        for o in m.mpc.obstacles:
            for pts in (starts, goals):
                c = np.hypot(pts[:, 0] - o.center_xy_m[0], pts[:, 1] - o.center_xy_m[1]) - o.radius_m
                assert c.min() >= D + 0.2 - 1e-3, p
        longest = float(np.linalg.norm(goals - starts, axis=1).max())
        assert m.sim.max_steps >= MIN_STEPS
        assert m.sim.max_steps >= 3 * longest / 0.5 / 0.1 - 1.0, p
        if family == "circle-swap-post":
            assert np.allclose(goals[:, :2], -starts[:, :2], atol=1e-3)
            assert np.linalg.norm(starts[:, :2], axis=1).min() >= 2.5 - 1e-3
            assert [(o.center_xy_m, o.radius_m) for o in m.mpc.obstacles] == [((0.0, 0.0), 0.3)]
        if family == "row-gates":
            assert np.all(np.sign(starts[:, 1]) == -np.sign(goals[:, 1])), p  # everyone crosses the line of posts
            assert all(o.center_xy_m[1] == 0.0 and 0.1 <= o.radius_m <= 0.3 for o in m.mpc.obstacles)
            xs = sorted((o.center_xy_m[0], o.radius_m) for o in m.mpc.obstacles)
            gaps = [b[0] - b[1] - a[0] - a[1] for a, b in zip(xs, xs[1:])]
            assert min(gaps) >= 2 * D + 0.3 - 1e-3 and max(gaps) <= 2 * D + 0.8 + 1e-3
            assert xs[0][0] < starts[:, 0].min() and xs[-1][0] > starts[:, 0].max()


def test_assignment_is_random_where_the_family_allows_it():
    # grid-line: the slots are a line; which agent takes which one varies with the seed
    orders = set()
    for seed in range(6):
        sc = generate("grid-line", 6, seed)
        d = sc.goals_xy - sc.goals_xy.mean(axis=0)
        axis = d[np.argmax(np.linalg.norm(d, axis=1))]
        orders.add(tuple(np.argsort(d @ axis)))
    assert len(orders) > 1


def test_cli_writes_one_line_per_file(tmp_path, capsys):
    assert agentd_main(["scenarios", "--family", "grid-line,row-gates", "--n", "4,5", "--seeds", "2", "--out", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    names = sorted(p.name for p in tmp_path.glob("*.toml"))
    assert len(lines) == 8 and len(names) == 8
    assert "row-gates-n5-s1.toml" in names and "grid-line-n4-s0.toml" in names
    assert all(line.split()[0].endswith(".toml") for line in lines)


@pytest.mark.parametrize("argv, flag", [
    (["--family", "spiral"], "--family"),
    (["--family", "grid-line,bogus"], "--family"),
    (["--n", "1"], "--n"),
    (["--n", "4,65"], "--n"),
    (["--n", "four"], "--n"),
    (["--seeds", "0"], "--seeds"),
])
def test_cli_bad_input_is_one_line_naming_the_flag(tmp_path, capsys, argv, flag):
    assert agentd_main(["scenarios", *argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("agentd scenarios: error: ") and flag in err[0]


def test_cli_bad_directory(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("")
    for out in (f, f / "sub"):
        assert agentd_main(["scenarios", "--n", "4", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--out" in err[0]


def test_module_entry_point_bad_input(tmp_path):
    r = subprocess.run([sys.executable, "-m", "sim.batch.scenarios", "--family", "nope", "--out", str(tmp_path)],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--family" in r.stderr


def test_generalization_flies_the_other_vehicles_on_the_dynamic_seeds(tmp_path):
    """--plants bebop2 (the 12-state plant with the Bebop 2's parameters) and rotorpy: their
    plant specs, and a real run of one generated mission with the Bebop's, which flies only
    the dynamic plant's seeds and sizes (N <= 12)."""
    from sim.batch.generalization import plant_spec

    assert (plant_spec("bebop2").kind, plant_spec("bebop2").vehicle) == ("dynamic", "bebop2")
    assert (plant_spec("rotorpy").kind, plant_spec("rotorpy").rate_hz) == ("rotorpy", 200.0)
    assert plant_spec("dynamic").vehicle == "generic_1kg"
    out = tmp_path / "gen"
    r = subprocess.run([sys.executable, "-m", "sim.batch.generalization", "--quick", "--families", "grid-line", "--n", "4,16",
                        "--plants", "bebop2", "--no-orca", "--out", str(out)], capture_output=True, text=True, cwd=ROOT,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "generalization.json").read_text())
    assert doc["settings"]["trials"] == {"bebop2": 1}  # N = 16 is beyond the dynamic plants' sizes
    (row,) = doc["trials"]
    assert (row["plant"], row["n"]) == ("bebop2", 4) and row["mpc"]["success"] and not row["mpc"]["below_D"]
    bad = subprocess.run([sys.executable, "-m", "sim.batch.generalization", "--plants", "bebop3", "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert bad.returncode == 2 and "bebop3" in bad.stderr and "rotorpy" in bad.stderr


def test_generalization_quick_smoke_run(tmp_path):
    """A real run: one generated grid-line mission of 4 agents, the MPC and ORCA."""
    pytest.importorskip("pyrvo")
    out = tmp_path / "gen"
    r = subprocess.run([sys.executable, "-m", "sim.batch.generalization", "--quick", "--families", "grid-line", "--n", "4",
                        "--plants", "kinematic", "--out", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "generalization.json").read_text())
    assert set(doc) == {"settings", "table", "trials"}
    assert doc["settings"]["trials"] == {"kinematic": 1}
    (row,) = doc["trials"]
    assert (row["family"], row["n"], row["seed"], row["plant"]) == ("grid-line", 4, 0, "kinematic")
    for who in ("mpc", "orca"):
        assert {"success", "below_D", "min_distance_continuous_m", "min_obstacle_clearance_continuous_m",
                "violation_steps_continuous"} <= set(row[who])
    assert [(t["family"], t["plant"]) for t in doc["table"]] == [("grid-line", "kinematic"), ("all", "kinematic")]
    for t in doc["table"]:
        for who in ("mpc", "orca"):
            g = t[who]
            assert set(g) == {"trials", "success", "below_D", "closest_pair_m", "closest_post_m", "median_time_s"}
            assert g["trials"] == 1 and 0 <= g["success"] <= 1 and 0 <= g["below_D"] <= 1
        b = t["both_formed"]  # the medians over the trials both formed
        assert b["trials"] == int(row["mpc"]["success"] and row["orca"]["success"])
        if b["trials"]:
            assert b["mpc_median_time_s"] == row["mpc"]["time_to_formation_s"]
            assert b["orca_median_time_s"] == row["orca"]["time_to_goal_s"]
    assert (out / "table.md").read_text().count("| grid-line | kinematic |") == 1
    assert "| all | kinematic |" in r.stdout
    assert "[1/1" in r.stderr  # progress


def _two_agents(dy: float) -> object:
    """a1 at (-3, 0) and a2 at (3, dy) swap places head on (offsets relative to the goals' centroid)."""
    return parse_mission({
        "mission": {"name": "head-on"}, "controller": {"T": 0.1, "Hp": 15, "Hu": 10}, "sim": {"max_steps": 300},
        "agents": [{"id": "a1", "start": [-3.0, 0.0, 1.0], "offset": [3.0, dy / 2, 0.0]},
                   {"id": "a2", "start": [3.0, dy, 1.0], "offset": [-3.0, -dy / 2, 0.0]}]})


@pytest.mark.parametrize("dy", [0.0, 0.05, -0.2])
def test_orca_crosses_two_agents_head_on_never_closer_than_D(dy):
    pytest.importorskip("pyrvo")
    from sim.batch.orca import fly_orca

    r = fly_orca(_two_agents(dy))
    if dy != 0.0:
        assert r["success"] and r["final_max_goal_error_m"] <= 0.05
    # (exactly head on, ORCA's reciprocal half-planes stay symmetric and the two may stop
    # face to face, D apart, for good: reaching the goal is not part of its guarantee)
    # ORCA's guarantee for two agents on the kinematic point: never closer than 2 r = D,
    # between ticks too (the referee's exact closest approach), up to RVO2's single precision
    assert r["min_distance_continuous_m"] >= D - 1e-4
    assert r["min_distance_m"] >= D - 1e-4
    assert r["min_distance_continuous_m"] < D + 0.05  # and it did have to evade


def test_orca_keeps_D_from_a_post_and_its_speed_limit():
    pytest.importorskip("pyrvo")
    from sim.batch.orca import OrcaSetup, fly_orca

    m = parse_mission({
        "mission": {"name": "post"}, "controller": {"T": 0.1, "Hp": 15, "Hu": 10}, "sim": {"max_steps": 300},
        "obstacles": [{"center": [0.0, 0.0], "radius": 0.3}],
        "agents": [{"id": "a1", "start": [-3.0, 0.01, 1.0], "offset": [3.0, 0.0, 0.0]},
                   {"id": "a2", "start": [3.0, 5.0, 1.0], "offset": [-3.0, 0.0, 0.0]}]})
    s = OrcaSetup(m)
    assert math.isclose(s.max_speed_m_s, math.sqrt(2)) and s.radius_m == D / 2
    # explicit goals: a1 must pass the post, which stands on its straight line; a2 stays where it is
    r = fly_orca(m, goals_m=np.array([[3.0, 0.0, 1.0], [3.0, 5.0, 1.0]]))
    assert r["success"]
    assert r["min_obstacle_clearance_continuous_m"] >= D - 1e-4
    assert r["time_to_goal_s"] >= 6.0 / math.sqrt(2)  # never faster than the speed limit


def test_a_generated_gate_crossing_that_stalled_near_its_slots_forms():
    """row-gates, N = 4, seed 13: the row crossing north waits at the gates, the consensus
    drags the formation south, and two agents stall in a gate 0.3 m from their slots. Until
    the deadlock watch counted an agent within D of its slot as making progress, they held
    there for the rest of the flight (formation error 0.60 m from step 90 to 300); now the
    watch sends one round after 3 deadlock_s and the fleet forms, never below D."""
    from agentd.config.mission import parse_mission
    from sim.batch.scenarios import generate
    from sim.batch.trial import run_trial, trial_summary

    sc = generate("row-gates", 4, 13)
    m = parse_mission(tomllib.loads(sc.toml()), source="row-gates-n4-s13.toml")
    s = trial_summary(run_trial(m, m.sim.seed), m.sim.seed)
    assert s["success"], s["final_formation_error_m"]
    assert s["min_distance_continuous_m"] >= m.mpc.avoidance.D - 1e-4
    assert s["min_obstacle_clearance_continuous_m"] >= m.mpc.avoidance.D - 1e-4


def test_another_clock_flies_the_same_budget_in_seconds(tmp_path):
    """`--set controller.T=...` keeps each generated file's budget in seconds: the steps of
    [sim] max_steps were written for the file's own T (sim.batch.scenarios.T_S)."""
    from sim.batch.generalization import _fly, budget_steps
    from sim.batch.scenarios import T_S, generate

    assert budget_steps(300, 0.1, 0.05) == 600 and budget_steps(429, 0.1, 0.2) == 215 and budget_steps(300, 0.1, 0.1) == 300
    sc = generate("grid-line", 4, 0, D=0.5)
    path = tmp_path / f"{sc.name}.toml"
    path.write_text(sc.toml())
    job = {"path": str(path), "name": sc.name, "family": "grid-line", "n": 4, "seed": 0, "plant": "kinematic",
           "max_steps": sc.max_steps, "posts": 0, "longest_m": sc.longest_m}
    row = _fly(({**job, "overrides": ["controller.T=0.05"]}, False))
    assert row["T_s"] == 0.05 and row["max_steps"] == budget_steps(sc.max_steps, T_S, 0.05) == 2 * sc.max_steps
    assert _fly(({**job, "overrides": ["controller.T=0.05", "sim.max_steps=50"]}, False))["max_steps"] == sc.max_steps  # asked: not rescaled
