"""`agentd launch` and the replay report of its recording agree on the same flight: the
ticks to the formation (both counted from the flight's tick 0, the first tick of a state
in a flight mode), the closest pair on the ticks and on the vehicles' true motion, and the
deadline misses (issue 15).

One real launch of `make demo`'s mission and settings (formation-4-post at T = 0.01 s: 4
daemons, a router, a recorder and the vehicle process, all on 127.0.0.1 with free ports),
with `--record` and `--report` as `make demo` runs it, stopped once formed (about 10 s on
2 cores). The launcher gets SIGINT if it overruns its bound, and every process of the
launch is killed by pid in the end (each has the test's own work directory in its argv).
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from fleetlib import MISSIONS, ROOT, agentd_argv

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]

POST = MISSIONS / "formation-4-post.toml"
LAUNCH_BOUND_S = 120.0  #: the launcher's own --timeout is 40 s; start-up, stop and the report come on top
#: the launch rounds its distances to 4 decimals; the report gives them unrounded
ROUNDED_M = 0.5e-4


def _processes_with(text: str) -> list[int]:
    """Pids of this user's processes whose command line holds ``text`` (the test's own
    work directory: only the processes of this test's launch)."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if any(text.encode() in a for a in argv):
            pids.append(int(d.name))
    return pids


def _launch(work: Path, *args: str) -> tuple[int, dict, str]:
    """Run `agentd launch` to the end; (exit status, JSON summary, stderr)."""
    out, err = work.parent / "launch.out", work.parent / "launch.err"
    with open(out, "wb") as fo, open(err, "wb") as fe:
        p = subprocess.Popen(agentd_argv("launch", *args, "--workdir", str(work)), cwd=ROOT, stdout=fo, stderr=fe,
                             stdin=subprocess.DEVNULL, start_new_session=True)
        try:
            p.wait(timeout=LAUNCH_BOUND_S)
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGINT)  # the launcher stops its fleet on the way out
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)
            pytest.fail(f"agentd launch did not end within {LAUNCH_BOUND_S:.0f} s:\n{err.read_text()[-3000:]}")
        finally:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
            for pid in _processes_with(str(work)):  # nothing of the launch outlives the test
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
    text = err.read_text()
    try:
        summary = json.loads(out.read_text())
    except ValueError:
        pytest.fail(f"agentd launch printed no summary (exit {p.returncode}):\n{text[-3000:]}")
    return p.returncode, summary, text


def test_launch_summary_and_replay_report_agree(tmp_path):
    rec, report_dir, work = tmp_path / "fleet.mcap", tmp_path / "report", tmp_path / "work"
    status, live, err = _launch(work, str(POST), "--until-formation", "--timeout", "40", "--record", str(rec),
                                "--report", str(report_dir), "--quiet")
    # a pair below D (a daemon-timing finding on a loaded host: tests/test_overload.py) fails
    # the launch but not this test: both sides must still report the same flight
    other = [p for p in live["problems"] if "closer than D" not in p]
    assert status in (0, 1) and not other, (status, live["problems"], err[-3000:])
    assert live["formation_reached"], live
    doc = json.loads((report_dir / "metrics.json").read_text())
    fleet, grid = doc["fleet"], doc["grid"]
    assert live["report"]["metrics"] == fleet  # what the launch printed is the report's headline

    # tick 0 and the counts from it
    assert grid["start_tick"] == live["start_grid_tick"]
    assert grid["start_command_tick"] is not None and grid["start_command_tick"] <= grid["start_tick"]
    assert fleet["formation_reached"] is True
    assert not any(k.endswith("_tick") for k in fleet), "grid ticks belong in the grid section"

    # deadline misses: each daemon's own counter, from its stats file (launch) and its final
    # status message (report)
    assert fleet["deadline_misses"] == live["deadline_misses"]
    assert {a: s["deadline_misses"] for a, s in doc["agents"].items()} == \
           {a: s["deadline_misses"] for a, s in live["per_agent"].items()}

    # the tick figures: the same state messages give the same positions, so the same
    # figures (the launch rounds to 4 decimals) -- as long as the launch's watcher had every
    # state in time (it closes a tick a few ticks behind the newest state; a later state is
    # in the recording but not in its figures) and placed no agent at a motion-capture pose
    if live["late_states"] == 0 and live["pose_ticks"] == 0:
        assert fleet["ticks_to_formation"] == live["ticks_to_formation"]
        assert grid["formation_tick"] == live["formation_grid_tick"]
        assert fleet["time_to_formation_s"] == pytest.approx(live["time_to_formation_s"], abs=1e-9)
        assert abs(fleet["min_distance_m"] - live["min_distance_m"]) <= ROUNDED_M + 1e-12
        assert fleet["closest_pair"] == live["closest_pair"]
        assert abs(fleet["min_obstacle_clearance_m"] - live["min_obstacle_clearance_m"]) <= ROUNDED_M + 1e-12
        assert fleet["steps_below_D"] == live["violation_ticks"]
    else:
        # a late state: the launch placed that agent at its older state, at most
        # max_stale_ticks old, over which it moved at most |u|max T per tick and axis
        from agentd.config.mission import load_mission
        from agentd.tools.replay import build_trial, load_recording

        result, g = build_trial(load_recording(str(rec)))
        flown = load_mission(POST).mpc.controller
        move_m = float(np.max(np.abs(flown.u_max))) * flown.T * max(1, live["max_stale_ticks"]) * math.sqrt(3)
        k = live["formation_grid_tick"] - g.first_tick
        assert result.formation_error_m[k] <= result.tolerance_m + 2 * move_m, (live["late_states"], k)
        assert abs(fleet["min_distance_m"] - live["min_distance_m"]) <= ROUNDED_M + 2 * move_m

    # the true motion: both judge the truth streams from the start command's stamp to the
    # last state in a flight mode, with the same referee. The launch judges the streams in
    # pieces as they come, the report in one: the judged instants (start + k * 5 ms at
    # wall-clock magnitudes, where a float's step is 2.4e-7 s) differ by float rounding,
    # well below 1e-5 m at these speeds, so the two 4-decimal figures are equal or 1e-4 apart
    assert not live["truth_silent"] and fleet["min_distance_continuous_m"] is not None
    if not live["truth_gap_steps"]:  # the launch's view of every stream had no hole
        assert abs(fleet["min_distance_continuous_m"] - live["min_distance_continuous_m"]) <= 1e-4 + 1e-12
        assert fleet["closest_pair_continuous"] == live["closest_pair_continuous"]
        assert abs(fleet["truth_judged_s"] - live["truth_judged_s"]) <= 0.005 + 1e-9  # one referee step
