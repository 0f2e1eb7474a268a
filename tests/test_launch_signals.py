"""`agentd launch` stopped by SIGTERM (systemd, a CI runner, `kill`) stops everything it
started, as SIGINT does: no router, vehicle process or daemon is left flying."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(120)


def _left_over(work: Path) -> list[str]:
    """Command lines of the live processes that name the launch's work directory."""
    out = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmd = (Path("/proc") / pid / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if str(work) in cmd and " -m pytest" not in cmd:
            out.append(f"{pid}: {cmd[:160]}")
    return out


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to list the processes left over")
def test_sigterm_stops_the_whole_fleet(tmp_path):
    work = tmp_path / "work"
    p = subprocess.Popen([sys.executable, "-m", "agentd.cli", "launch", str(ROOT / "deploy" / "missions" / "formation-4-post.toml"),
                          "--duration", "60", "--workdir", str(work), "--set", "controller.T=0.05"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and p.poll() is None and len(list(work.glob("a*.log"))) < 4:
            time.sleep(0.2)  # the daemons' logs appear as they are started
        time.sleep(3.0)  # and the fleet flies
        assert p.poll() is None, p.stderr.read()[-2000:]
        assert len(_left_over(work)) >= 5, "router, the vehicles and 4 daemons are running"
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=60)
        assert "Traceback" not in err, err[-2000:]
        deadline = time.monotonic() + 10
        while _left_over(work) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert _left_over(work) == [], "\n".join(_left_over(work))
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
        for line in _left_over(work):
            try:
                os.kill(int(line.split(":")[0]), signal.SIGKILL)
            except OSError:
                pass
