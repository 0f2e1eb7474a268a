"""A fleet of real daemon processes on 127.0.0.1 for the integration tests.

Everything is real: `agentd router`, `agentd record`, one `agentd run` per agent (each
from a machine file written by :func:`agentd.config.machine.write_machine_file`), free ports, and
a watcher session of the test's own (:class:`agentd.tools.launch.FleetWatch`). Every process is
stopped (SIGTERM, then SIGKILL) by :meth:`LocalFleet.close`, which the fixtures call in
a ``finally``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from agentd.bus import wire
from agentd.tools.launch import FleetWatch, free_port
from agentd.config.machine import write_machine_file
from agentd.config.mission import load_mission
from agentd.bus.transport import open_session, tool_settings

ROOT = Path(__file__).resolve().parents[1]
MISSIONS = ROOT / "deploy" / "missions"
#: formation-4-post on a 0.05 s clock, the T = 0.01 problem per tick (inputs x 1/5, gamma x 25;
#: a bare T = 0.05 with the T = 0.01 weights lets the fleet drift off after forming), for
#: tests about something else than the 100 Hz clock: at 100 Hz, 4 daemons with a router, a
#: recorder and more on 2 cores miss deadlines, and the recordings are five times longer.
#: The tolerance: emulated vehicles' velocity lag leaves a wobble of a few cm
POST_T50 = ("controller.T=0.05", "controller.gamma=75", "controller.u_min=-1", "controller.u_max=1",
            "sim.formation_tolerance_m=0.08")


def set_args(overrides) -> list[str]:
    """`--set KEY=VALUE` arguments, one pair per override."""
    return [a for ov in overrides for a in ("--set", ov)]
#: the PX4 emulator's heartbeat in tests about what follows a start (Hz). PX4 sends HEARTBEAT
#: at 1 Hz and the drivers confirm arming and OFFBOARD from it, so a start at PX4's rate waits
#: about 3 s on heartbeats alone; the start tests and the fleet's launches keep PX4's 1 Hz.
PX4_TEST_HEARTBEAT_HZ = 5.0


def agentd_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "agentd.cli", *args]


def wait_for(cond, timeout_s: float, what: str, poll_s: float = 0.05):
    """Poll ``cond()`` until it is truthy (returns it) or fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


class Proc:
    def __init__(self, name: str, argv: list[str], log_path: Path):
        self.name, self.argv, self.log_path = name, argv, log_path
        self._termed = False
        self._log = open(log_path, "ab")
        self.popen = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                      cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"}, start_new_session=True)

    def alive(self) -> bool:
        return self.popen.poll() is None

    def terminate(self) -> None:
        """SIGTERM, once."""
        if self.popen.poll() is None and not self._termed:
            self._termed = True
            self.popen.send_signal(signal.SIGTERM)

    def stop(self, timeout_s: float = 15.0) -> int:
        if self.popen.poll() is None:
            self.terminate()
            try:
                self.popen.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout=5)
        if not self._log.closed:
            self._log.close()
        return self.popen.returncode

    def kill(self) -> None:
        self.popen.kill()
        self.popen.wait(timeout=5)

    def text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""


class LocalFleet:
    """Router + optional recorder + one daemon per agent of ``mission_file``."""

    def __init__(self, tmp: Path, mission_file: str | Path, *, mission_set: tuple[str, ...] = (),
                 daemon: dict | None = None, record: bool = True, state_files: bool = False):
        self.tmp = Path(tmp)
        self.mission_file = str(mission_file)
        self.mission_set = tuple(mission_set)
        self.mission = load_mission(self.mission_file, self.mission_set)
        self.fleet = self.mission.fleet
        self.ids = self.mission.ids
        self.daemon_keys = {"start": "command", "status_period_s": 0.2, **(daemon or {})}
        self.state_files = state_files
        self.router: Proc | None = None
        self.recorder: Proc | None = None
        self.daemons: dict[str, Proc] = {}
        self.others: list[Proc] = []
        self.session = None
        self.watch: FleetWatch | None = None
        self.record_path = self.tmp / "fleet.mcap" if record else None
        self.endpoint = ""

    # ----------------------------------------------------------------- start
    def start(self, startup_timeout_s: float = 60.0) -> "LocalFleet":
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        ready = self.tmp / "router.ready"
        self.router = Proc("router", agentd_argv("router", "--listen", self.endpoint, "--ready-file", str(ready)), self.tmp / "router.log")
        wait_for(lambda: ready.exists() or not self.router.alive(), 20, "the router")
        assert self.router.alive(), self.router.text()
        if self.record_path is not None:
            ready = self.tmp / "recorder.ready"
            self.recorder = Proc("recorder", agentd_argv("record", "--fleet", self.fleet, "--out", str(self.record_path),
                                                         "--connect", self.endpoint, "--ready-file", str(ready), "--quiet"),
                                 self.tmp / "recorder.log")
            wait_for(lambda: ready.exists() or not self.recorder.alive(), 20, "the recorder")
            assert self.recorder.alive(), self.recorder.text()
        self.session = open_session(tool_settings([self.endpoint]), what="test watcher")
        self.watch = FleetWatch(self.session, self.mission)
        for a in self.ids:
            self.start_daemon(a)
        wait_for(lambda: set(self.ids) <= self.watch.ever_alive or self._crashed(), startup_timeout_s, "every daemon's token")
        assert not self._crashed(), self._crash_text()
        return self

    def machine_file(self, agent_id: str, **daemon_over) -> Path:
        path = self.tmp / f"{agent_id}.toml"
        tables = {}
        if self.state_files:
            tables["kinematic"] = {"state_file": str(self.tmp / f"{agent_id}.plant.json")}
        write_machine_file(path, mission_path=self.mission_file, agent_id=agent_id, listen=(), connect=(self.endpoint,),
                           mode="client", daemon={**self.daemon_keys, **daemon_over}, log={"level": "info"},
                           driver_tables=tables or None)
        return path

    def start_daemon(self, agent_id: str, **daemon_over) -> Proc:
        path = self.machine_file(agent_id, **daemon_over)
        argv = agentd_argv("run", "--config", str(path), "--stats", str(self.tmp / f"{agent_id}.stats.json"))
        for ov in self.mission_set:
            argv += ["--mission-set", ov]
        p = Proc(agent_id, argv, self.tmp / f"{agent_id}.log")
        self.daemons[agent_id] = p
        return p

    def kill(self, agent_id: str) -> None:
        """SIGKILL a daemon; it no longer counts as a crash (see :meth:`assert_running`)."""
        p = self.daemons.pop(agent_id)
        p.kill()
        self.others.append(p)

    def command(self, name: str, offsets: dict | None = None) -> None:
        msg = wire.CmdMsg(sender="test", seq=time.time_ns() & (2**62 - 1), stamp_s=time.time(), command=name, offsets=offsets or {})
        self.session.put(wire.cmd_key(self.fleet, name), wire.encode(msg))

    def fly(self) -> None:
        time.sleep(0.5)  # every daemon hears every other before the start
        self.watch.mark_start()
        self.command("start")

    # ----------------------------------------------------------------- checks
    def _crashed(self) -> list[Proc]:
        return [p for p in [self.router, self.recorder, *self.daemons.values()] if p is not None and not p.alive()]

    def _crash_text(self) -> str:
        return "\n".join(f"--- {p.name} exited {p.popen.returncode}:\n{p.text()[-3000:]}" for p in self._crashed())

    def assert_running(self) -> None:
        assert not self._crashed(), self._crash_text()

    def wait_formation(self, timeout_s: float) -> dict:
        def done():
            self.assert_running()
            return self.watch.snapshot()["formation_reached"]

        wait_for(done, timeout_s, "the formation")
        return self.watch.snapshot()

    # ----------------------------------------------------------------- stop
    def stop_daemons(self) -> dict[str, int]:
        for p in self.daemons.values():
            p.terminate()
        return {a: p.stop() for a, p in self.daemons.items()}

    def close(self) -> None:
        try:
            for p in self.daemons.values():
                if p.popen.returncode is None:
                    p.stop()
            time.sleep(0.3)
            if self.recorder is not None and self.recorder.popen.returncode is None:
                self.recorder.stop()
        finally:
            if self.watch is not None:
                self.watch.close()
            if self.session is not None:
                self.session.close()
                self.session = None
            for p in [*self.others, self.router]:
                if p is not None and p.popen.returncode is None:
                    p.stop()
