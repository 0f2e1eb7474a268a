"""Fixtures shared by several test modules."""

from __future__ import annotations

import json
import subprocess

import pytest

from fleetlib import MISSIONS, POST_T50, ROOT, agentd_argv, set_args


#: The test modules that run alone (`make test` runs them after the rest, one test at a time):
#: they start fleets of daemon processes, routers and vehicles in real time, or load the CPU
#: on purpose, and judge deadlines, gaps and safety on a host that nothing else loads. The
#: rest of the suite (the maths, the batch simulator, one driver against one emulator) runs
#: on two workers (pytest-xdist) first. `pytest` alone runs everything one test at a time.
ALONE = {
    "test_ahead.py", "test_cmd_path.py", "test_daemon.py", "test_deploy.py", "test_faults.py", "test_fleet.py",
    "test_foxglove.py", "test_lagging_daemons.py", "test_launch_signals.py", "test_moving_fleet.py",
    "test_overload.py", "test_plant_vehicle.py", "test_replay.py", "test_report_agrees.py", "test_security.py",
    "test_view.py",
}


def pytest_configure(config):
    config.addinivalue_line("markers", "alone: runs with no other test beside it (tests/conftest.py ALONE)")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in ALONE or "post_t50_flight" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.alone)


@pytest.fixture(scope="session")
def post_t50_flight(tmp_path_factory):
    """One real `agentd launch` of formation-4-post on a 0.05 s clock (fleetlib.POST_T50), to
    the formation, recorded with --foxglove and reported: 4 daemon processes, a router, the
    recorder and the vehicle process on 127.0.0.1. The recording, the replay report and the
    launch's work directory (machine files, logs, each daemon's stats) serve the tests of the
    recording (tests/test_fleet.py) and of the Foxglove export (tests/test_foxglove.py): one
    flight instead of two. The raw bus channels of a --foxglove recording are those of any
    other (tests/test_foxglove.py checks that)."""
    d = tmp_path_factory.mktemp("post-t50")
    rec, report, work = d / "fleet.mcap", d / "report", d / "work"
    p = subprocess.run(agentd_argv("launch", str(MISSIONS / "formation-4-post.toml"), *set_args(POST_T50),
                                   "--until-formation", "--timeout", "60", "--record", str(rec), "--foxglove",
                                   "--report", str(report), "--workdir", str(work), "--quiet"),
                       cwd=ROOT, capture_output=True, text=True, timeout=180)
    return {"dir": d, "recording": rec, "report_dir": report, "work": work, "returncode": p.returncode,
            "stderr": p.stderr, "launch": json.loads(p.stdout) if p.stdout.strip() else {}}
