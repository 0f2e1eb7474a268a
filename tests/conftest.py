"""Fixtures shared by several test modules."""

from __future__ import annotations

import json
import subprocess

import pytest

from fleetlib import MISSIONS, POST_T50, ROOT, agentd_argv, set_args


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
