"""The `agentd` command line, run as a real process (`python -m agentd.cli ...`).

Every call goes through subprocess with a timeout; outputs go to tmp_path. The figures
checked here come from real simulations of the shipped missions.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from agentd.config.mission import load_mission, mission_to_dict

ROOT = Path(__file__).resolve().parents[1]
MISSIONS_DIR = ROOT / "deploy" / "missions"
SWAP2 = MISSIONS_DIR / "swap-square-2.toml"
SWAP_SQUARES = sorted(MISSIONS_DIR.glob("swap-square-*.toml"))
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PLOTS = ["paths.png", "distances.png", "inputs.png", "formation_error.png"]
TIMEOUT_S = 120


def agentd(*args, cwd: Path = ROOT, timeout: float = TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "agentd.cli", *map(str, args)],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def ok_json(proc: subprocess.CompletedProcess) -> dict:
    """stdout of a successful run: exactly one JSON object (json.loads rejects trailing data)."""
    assert proc.returncode == 0, f"exit {proc.returncode}\nstderr:\n{proc.stderr}"
    assert "Traceback" not in proc.stderr, proc.stderr
    out = json.loads(proc.stdout)
    assert isinstance(out, dict), type(out)
    return out


def without_elapsed(d: dict) -> dict:
    return {k: v for k, v in d.items() if k != "elapsed_s"}


def is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def resolved(path: Path, overrides=()) -> dict:
    """What `parameters` must be: the resolved mission, through JSON."""
    return json.loads(json.dumps(mission_to_dict(load_mission(path, list(overrides)))))


# --------------------------------------------------------------------------- agentd sim


def test_sim_prints_one_json_summary_with_typed_figures():
    out = ok_json(agentd("sim", SWAP2))
    for key in ("trials", "success_rate", "trials_with_violation", "min_distance_m", "iterations_to_formation", "parameters"):
        assert key in out, f"missing {key!r} in {sorted(out)}"
    assert is_int(out["trials"]) and out["trials"] == 1
    assert isinstance(out["success_rate"], float)  # its value: below
    assert is_int(out["trials_with_violation"])
    assert isinstance(out["min_distance_m"], float) and out["min_distance_m"] > 0
    its = out["iterations_to_formation"]
    assert isinstance(its, dict) and {"median", "max"} <= set(its)
    # the shipped swap succeeds with the mission's defaults, so the figures are numbers
    assert out["success_rate"] == 1.0
    assert out["trials_with_violation"] == 0
    assert out["seeds_not_formed"] == [] and out["seeds_below_D"] == []  # which trials to fly again: none
    assert out["min_distance_m"] >= load_mission(SWAP2).mpc.avoidance.D
    assert is_number(its["median"]) and is_int(its["max"]) and 0 < its["median"] <= its["max"]
    assert its["max"] <= out["parameters"]["sim"]["max_steps"]
    assert out["parameters"] == resolved(SWAP2)
    assert out["seed"] == load_mission(SWAP2).sim.seed


@pytest.mark.parametrize("mode", ["hard", "soft", "both"])
@pytest.mark.parametrize("path", SWAP_SQUARES, ids=lambda p: p.stem)
def test_sim_set_overrides_are_reflected_in_parameters(path, mode):
    overrides = ["controller.architecture=decentralized", f"avoidance.mode={mode}", "sim.max_steps=60"]
    args = ["sim", path, "--trials", "1"]
    for ov in overrides:
        args += ["--set", ov]
    out = ok_json(agentd(*args))
    p = out["parameters"]
    assert p["controller"]["architecture"] == "decentralized"
    assert p["avoidance"]["mode"] == mode
    assert p["sim"]["max_steps"] == 60
    # 60 steps to reach the formation, then the settle period (sim.settle_s) when it was reached
    settle = round(p["sim"]["settle_s"] / p["controller"]["T"])
    assert out["steps"] == 60 if out["successes"] == 0 else out["steps"] <= 60 + settle
    assert out["seeds_not_formed"] == ([] if out["successes"] else [out["seed"]])
    assert p["mission"]["name"] == path.stem
    # everything else is the file's: the whole resolved mission equals the in-process one
    assert p == resolved(path, overrides)
    assert p["controller"]["Hp"] == load_mission(path).mpc.controller.Hp


def test_sim_trials_jobs_progress_and_determinism():
    args = ["sim", SWAP2, "--trials", "4", "--jobs", "2", "--seed", "5"]
    loud = agentd(*args)
    a = ok_json(loud)
    assert a["trials"] == 4
    assert a["seed"] == 5
    # tqdm's bar on stderr: "swap-square-2:  50%|█████     | 2/4 [...trial/s]"
    assert "swap-square-2" in loud.stderr and "/4" in loud.stderr and "trial" in loud.stderr, loud.stderr
    assert "%|" in loud.stderr, loud.stderr

    quiet = agentd(*args, "--quiet")
    b = ok_json(quiet)
    assert quiet.stderr.strip() == "", quiet.stderr
    assert without_elapsed(a) == without_elapsed(b)  # same seed, same figures to the last bit

    # the number of worker processes does not change the results either
    c = ok_json(agentd("sim", SWAP2, "--trials", "4", "--jobs", "1", "--seed", "5", "--quiet"))
    assert without_elapsed(c) == without_elapsed(a)

    # seeds 105..108 share none of 5..8; the mission has neighbour noise
    assert load_mission(SWAP2).sim.neighbor_noise_std_m > 0
    d = ok_json(agentd("sim", SWAP2, "--trials", "4", "--jobs", "2", "--seed", "105", "--quiet"))
    assert d["trials"] == 4 and d["seed"] == 105
    assert d["min_distance_m"] != a["min_distance_m"], (a["min_distance_m"], d["min_distance_m"])


def test_sim_out_single_trial_writes_summary_and_plots(tmp_path):
    out_dir = tmp_path / "one"
    proc = agentd("sim", SWAP2, "--out", out_dir)
    out = ok_json(proc)
    summary = out_dir / "summary.json"
    assert summary.read_text() == proc.stdout  # same text as stdout, byte for byte
    assert json.loads(summary.read_text()) == out
    for name in PLOTS:
        f = out_dir / name
        assert f.is_file(), f"{name} not written; dir has {sorted(p.name for p in out_dir.iterdir())}"
        data = f.read_bytes()
        assert data[:8] == PNG_SIGNATURE, (name, data[:8])
        assert len(data) > 1000, (name, len(data))
    assert not (out_dir / "trials.json").exists()


def test_sim_out_several_trials_writes_summary_and_trials(tmp_path):
    out_dir = tmp_path / "three"
    proc = agentd("sim", SWAP2, "--trials", "3", "--seed", "7", "--quiet", "--out", out_dir)
    out = ok_json(proc)
    assert (out_dir / "summary.json").read_text() == proc.stdout
    trials = json.loads((out_dir / "trials.json").read_text())
    assert isinstance(trials, list) and len(trials) == 3
    assert [t["seed"] for t in trials] == [7, 8, 9]
    for t in trials:
        assert isinstance(t, dict)
        assert isinstance(t["success"], bool)
        assert isinstance(t["min_distance_m"], float) and t["min_distance_m"] > 0
        assert is_int(t["violation_steps"]) and is_int(t["steps"])
    # the aggregate is made of these trials
    assert out["trials"] == 3
    assert out["min_distance_m"] == min(t["min_distance_m"] for t in trials)
    assert out["success_rate"] == sum(t["success"] for t in trials) / 3
    assert not any((out_dir / name).exists() for name in PLOTS)


# --------------------------------------------------------------------------- bad input


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _mission_text(controller_extra: str = "", hp: int = 15, hu: int = 10) -> str:
    return (
        '[mission]\nname = "tiny"\n'
        f"[controller]\nT = 0.01\nHp = {hp}\nHu = {hu}\n{controller_extra}"
        '[[agents]]\nid = "a1"\nstart = [0.0, 0.0, 1.0]\noffset = [0.0, 0.0, 0.0]\n'
    )


def _usage_error(proc: subprocess.CompletedProcess, *must_name: str) -> str:
    assert proc.returncode == 2, f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    assert "Traceback" not in proc.stderr, proc.stderr
    assert proc.stdout == "", proc.stdout
    err = proc.stderr.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("agentd sim: error: "), err
    for word in must_name:
        assert word in err, f"{word!r} not in {err!r}"
    return err


def test_bad_input_unknown_key_in_a_mission_file(tmp_path):
    f = _write(tmp_path, "unknown.toml", _mission_text("bogus_key = 1\n"))
    _usage_error(agentd("sim", f), str(f), "controller.bogus_key", "unknown")


def test_bad_input_hu_greater_than_hp_in_a_mission_file(tmp_path):
    f = _write(tmp_path, "hu.toml", _mission_text(hp=5, hu=8))
    _usage_error(agentd("sim", f), str(f), "controller.Hu", "Hp")


def test_bad_input_hu_greater_than_hp_by_override():
    _usage_error(agentd("sim", SWAP2, "--set", "controller.Hu=20"), str(SWAP2), "controller.Hu", "controller.Hu=20")


def test_bad_input_hp_zero_by_override():
    _usage_error(agentd("sim", SWAP2, "--set", "controller.Hp=0"), str(SWAP2), "controller.Hp", "controller.Hp=0")


def test_bad_input_unknown_override_key():
    _usage_error(agentd("sim", SWAP2, "--set", "no.such=1"), str(SWAP2), "no.such")


def test_bad_input_missing_mission_file(tmp_path):
    missing = tmp_path / "nowhere" / "missing.toml"
    _usage_error(agentd("sim", missing), str(missing), "no such mission file")


def test_bad_input_zero_trials():
    _usage_error(agentd("sim", SWAP2, "--trials", "0"), "--trials")


# Known bugs (see the report): these user mistakes end in a traceback, exit status 1.
# strict: once fixed they XPASS, which fails the run, so the marker gets removed.


def test_bad_input_out_is_an_existing_file(tmp_path):
    f = _write(tmp_path, "not-a-dir", "")
    _usage_error(agentd("sim", SWAP2, "--set", "sim.max_steps=5", "--out", f), str(f))


def test_bad_input_negative_seed():
    _usage_error(agentd("sim", SWAP2, "--set", "sim.max_steps=5", "--seed", "-1"), "--seed")


# --------------------------------------------------------------------------- agentd bench


def test_bench_prints_latency_figures():
    out = ok_json(agentd("bench", "--neighbors", "3", "--ticks", "20", "--backend", "daqp"))
    assert out["neighbors"] == 3 and out["agents"] == 4 and out["setup"]["backend"] == "daqp"
    assert out["ticks_per_agent"] == 20 and out["samples"] == 80
    for table in ("tick_ms", "solver_run_time_ms"):
        for stat in ("median", "p99"):
            v = out[table][stat]
            assert is_number(v) and v > 0, (table, stat, v)
    # a tick is the solve plus the assembly around it
    assert out["tick_ms"]["median"] >= out["solver_run_time_ms"]["median"]
    r = out["tick_to_solve_ratio"]
    assert is_number(r) and r > 0
    assert r == pytest.approx(out["tick_ms"]["median"] / out["solver_run_time_ms"]["median"])
    assert out["fallbacks"] == 0
    assert out["slack_set_stages"] is None  # the planes: DAQP solves the whole QP


def test_bench_tells_which_stage_of_the_slack_set_answered():
    """The thesis's rows with more slacks than inputs (29 neighbours at 3 steps: 87): every
    tick of every agent is counted under the stage that answered it."""
    out = ok_json(agentd("bench", "--neighbors", "29", "--ticks", "3", "--backend", "daqp", "--hard-form", "per_step"))
    st = out["slack_set_stages"]
    assert set(st) == {"no_slack", "some_slacks", "whole_qp"} and all(type(v) is int and v >= 0 for v in st.values())
    assert sum(st.values()) == out["samples"] == 30 * 3


def test_bench_runs_every_count_and_backend_and_refuses_an_unknown_one():
    runs = ok_json(agentd("bench", "--neighbors", "2,3", "--ticks", "5", "--backend", "daqp,osqp", "--quiet"))["runs"]
    assert [(r["neighbors"], r["setup"]["backend"]) for r in runs] == [(2, "daqp"), (2, "osqp"), (3, "daqp"), (3, "osqp")]
    p = agentd("bench", "--backend", "gurobi", "--ticks", "5")
    assert p.returncode == 2 and "installed backends are" in p.stderr and "osqp" in p.stderr


# --------------------------------------------------------------------------- the table of subcommands


def test_help_lists_every_subcommand_once_under_its_group():
    from agentd.cli import GROUPS, build_parser

    proc = agentd("--help")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    heads = [i for i, line in enumerate(lines) if any(line.startswith(f"  {g}: ") for g, _w, _n in GROUPS)]
    assert [lines[i].split(":")[0].strip() for i in heads] == [g for g, _w, _n in GROUPS]
    listed: dict[str, str] = {}
    for k, i in enumerate(heads):
        group = lines[i].split(":")[0].strip()
        for line in lines[i + 1: heads[k + 1] if k + 1 < len(heads) else len(lines)]:
            if line.startswith("    ") and line.split():
                name = line.split()[0]
                assert name not in listed, f"{name} listed twice"
                listed[name] = group
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert sorted(listed) == sorted(sub.choices), "every registered subcommand is listed, and only those"
    assert listed["run"] == "fly" and listed["sim"] == "simulate" and listed["certs"] == "deploy"


def test_a_subcommand_missing_from_the_groups_is_a_programming_error(monkeypatch):
    import agentd.cli as cli

    monkeypatch.setattr(cli, "GROUPS", tuple((g, w, tuple(n for n in names if n != "bench")) for g, w, names in cli.GROUPS))
    with pytest.raises(RuntimeError, match="GROUPS"):
        cli.build_parser()


def test_bench_wire_prints_what_each_message_costs_and_refuses_a_plan_the_wire_cannot_carry():
    r = agentd("bench-wire", "--calls", "20", "--quiet")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out["per_call"]) == {"decode_state", "encode_state", "decode_vehicle_state"}
    assert all(0 < c["median_us"] <= c["p99_us"] < 1e5 for c in out["per_call"].values()), out
    assert out["bytes"]["state"] > 8 * 3 * (10 + 15)  # the state carries its plan (Hu = 10, Hp = 15 rows of 3 floats)
    bad = agentd("bench-wire", "--hu", "65")
    assert bad.returncode == 2 and "--hu" in bad.stderr and "Traceback" not in bad.stderr, bad.stderr


def test_bench_wire_bus_measures_a_real_fleetbus_hearing_its_neighbours_over_zenoh():
    """`agentd bench-wire --bus N`: a publisher process of N neighbours on 127.0.0.1, one
    FleetBus hearing them; every message arrives, and what it cost is reported."""
    r = agentd("bench-wire", "--bus", "3", "--rate", "20", "--seconds", "1.0", "--quiet")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["expected"] == 60 and 0.9 * out["expected"] <= out["messages"] <= out["expected"] + 3 * 3, out
    assert out["drops"] == 0 and out["us_per_neighbour_tick"] > 0 and out["callback_us_per_message"] > 0, out
    bad = agentd("bench-wire", "--bus", "300")
    assert bad.returncode == 2 and "--bus" in bad.stderr and "Traceback" not in bad.stderr, bad.stderr
