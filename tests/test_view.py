"""`agentd view` against a third-party client of the Foxglove WebSocket protocol.

The client is tests/node/ws_client.mjs (@foxglove/ws-protocol's FoxgloveClient over the `ws`
package, protobufjs decoding with the schemas the server advertises): nothing of ours on the
client side. A real fleet flies (`agentd launch --view --record`), the client subscribes while
it flies, and what it decoded is compared with the agents' state messages in the recording.
Everything is on 127.0.0.1 with free ports; every wait is bounded and every process stopped.
"""

from __future__ import annotations

import json
import os
import queue
import re
import shutil
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest

from agentd.tools.launch import free_port
from agentd.config.mission import load_mission
from agentd.tools.replay import load_recording
from fleetlib import MISSIONS, POST_T50, ROOT, agentd_argv, set_args

pytestmark = [pytest.mark.timeout(180)]

POST = MISSIONS / "formation-4-post.toml"
NODE_DIR = ROOT / "tests" / "node"
CLIENT = NODE_DIR / "ws_client.mjs"
FLIGHT_S = 4.0  #: the launch's --duration (s of flight after the start command)
#: the client is stopped once it has this many frames of the flight (2 s at 20 Hz), or 1 s
#: before the flight ends: on a loaded 2-core host the view's frames come late (over 1 s
#: seen at T = 0.01 s while other tests flew fleets of their own)
WANT_FRAMES = 40
MIN_FRAMES = 10  #: and fewer than this is a failure
CLIENT_MAX_S = 90.0  #: the client's own bound (it is stopped long before)
#: Every hop carries the positions as IEEE doubles: msgpack float64 on the bus, protobuf
#: `double` to the client, a JavaScript number, JSON written by V8 as the shortest string that
#: reads back as the same double and read by Python's float(). Nothing rounds, so the client's
#: numbers are the recorded ones exactly; 1e-9 m leaves room only for a reader's last bit.
TOL_M = 1e-9
URL_LINE = re.compile(r"agentd launch: live view on (ws://127\.0\.0\.1:\d+)")
STARTED_LINE = re.compile(r"agentd launch: \d+ daemons up in .*; started")
CONNECTED_LINE = re.compile(r"ws_client: connected to ")


def _client_or_skip() -> str:
    """The node binary; skips (naming what to install) when node or the client's packages are missing."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("needs Node.js: `node` is not on PATH (install nodejs and npm, then `make .venv/.installed` "
                    "or `npm ci --prefix tests/node`)")
    need = [NODE_DIR / "node_modules" / p / "package.json" for p in ("@foxglove/ws-protocol", "ws", "protobufjs")]
    if not all(p.is_file() for p in need):
        pytest.skip("needs tests/node/node_modules: run `make .venv/.installed` or `npm ci --prefix tests/node`")
    return node


class _Lines:
    """Reads a pipe's lines on a thread of its own; ``wait(pattern, timeout_s)`` finds one."""

    def __init__(self, pipe) -> None:
        self.lines: list[str] = []
        self._q: queue.Queue[str | None] = queue.Queue()
        self._t = threading.Thread(target=self._read, args=(pipe,), daemon=True)
        self._t.start()

    def _read(self, pipe) -> None:
        for line in pipe:
            self._q.put(line)
        self._q.put(None)

    def wait(self, pattern: re.Pattern, timeout_s: float) -> re.Match | None:
        """The first match of a line read from now on (or already queued); None at EOF or timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            try:
                line = self._q.get(timeout=left)
            except queue.Empty:
                return None
            if line is None:
                return None
            self.lines.append(line)
            m = pattern.search(line)
            if m:
                return m

    def drain(self, timeout_s: float = 5.0) -> str:
        self._t.join(timeout=timeout_s)
        while True:
            try:
                line = self._q.get_nowait()
            except queue.Empty:
                break
            if line is not None:
                self.lines.append(line)
        return "".join(self.lines)


class _Tail:
    """The JSON lines another process has written to a file so far (complete lines only)."""

    def __init__(self, path: Path) -> None:
        self._path, self._at, self._part, self.rows = path, 0, b"", []

    def read(self) -> list[dict]:
        with open(self._path, "rb") as f:
            f.seek(self._at)
            data = f.read()
        self._at += len(data)
        *lines, self._part = (self._part + data).split(b"\n")
        self.rows += [json.loads(line) for line in lines if line]
        return self.rows


def _children(pid: int) -> list[int]:
    """The pids of a process's children (Linux /proc; empty where it cannot be read)."""
    kids: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            kids += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return kids


def _stop(p: subprocess.Popen, timeout_s: float = 30.0) -> None:
    """SIGINT, which `agentd launch` turns into stopping its fleet (a SIGTERM ends the launch at
    once and leaves its processes running); if it has not ended in ``timeout_s``, SIGKILL of
    its children's process groups and its own (each of its processes has a session of its own)."""
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            for pid in [*_children(p.pid), p.pid]:
                try:
                    os.killpg(pid, signal.SIGKILL)
                except OSError:
                    pass
            p.wait(timeout=10)


def _frames(rows: list[dict], ids: list[str]) -> list[dict]:
    """The client's messages grouped into frames: one frame's messages share the log time the
    server sends as the protocol's timestamp. Only complete frames (scene, poses, every agent's
    metrics) are kept, in order."""
    by_ns: dict[int, dict] = {}
    for r in rows:
        by_ns.setdefault(r["receive_time_ns"], {})[r["topic"]] = r["message"]
    want = {"/scene", "/poses", *(f"/agent/{i}/metrics" for i in ids)}
    return [by_ns[ns] | {"ns": ns} for ns in sorted(by_ns) if want <= set(by_ns[ns])]


@pytest.mark.slow
def test_a_foxglove_client_decodes_the_live_scene_and_poses_as_recorded(tmp_path):
    """A real fleet (formation-4-post at T = 0.05 s, 4 daemons) flies with `--view --record`;
    the node client subscribes to /scene, /poses and the metrics while it flies and decodes them
    with the advertised schemas. Every agent of the mission is in every scene and every PosesInFrame, and
    each position the client got (the cylinder's and the pose's) is the one of that agent's state
    message of the same tick in the recording (the tick from the agent's metrics of the frame)."""
    node = _client_or_skip()
    mission = load_mission(POST, list(POST_T50))
    ids = list(mission.ids)
    rec, work = tmp_path / "post.mcap", tmp_path / "work"
    topics = ["/scene", "/poses", "/fleet/metrics", *(f"/agent/{i}/metrics" for i in ids)]
    client_path = tmp_path / "client.jsonl"
    out, client_out = open(tmp_path / "launch.json", "w+"), open(client_path, "w")
    launch = subprocess.Popen(agentd_argv("launch", str(POST), "--duration", str(FLIGHT_S), "--view", "--view-port", "0",
                                          "--record", str(rec), "--workdir", str(work), *set_args(POST_T50)),
                              cwd=ROOT, stdout=out, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
                              env={**os.environ, "PYTHONUNBUFFERED": "1"}, start_new_session=True)
    err = _Lines(launch.stderr)
    client = None
    try:
        m = err.wait(URL_LINE, 60)
        assert m, f"no live view line from agentd launch:\n{err.drain()[-3000:]}"
        url = m.group(1)
        # the client connects while the daemons start, and is stopped during the flight (see
        # WANT_FRAMES); its stdout goes to a file (a frame is 8 lines: a pipe would fill)
        client = subprocess.Popen([node, str(CLIENT), url, str(CLIENT_MAX_S), *topics], cwd=NODE_DIR, stdout=client_out,
                                  stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True, start_new_session=True)
        client_err = _Lines(client.stderr)
        assert client_err.wait(CONNECTED_LINE, 60), f"ws_client did not connect:\n{client_err.drain()}"
        assert err.wait(STARTED_LINE, 60), f"the fleet did not start:\n{err.drain()[-3000:]}"
        started_ns = time.time_ns()  # a frame's timestamp is the view's clock when its last state came
        stop_at = time.monotonic() + FLIGHT_S - 1.0
        tail = _Tail(client_path)
        while time.monotonic() < stop_at and client.poll() is None:
            if sum(1 for r in tail.read() if r["topic"] == "/poses" and r["receive_time_ns"] > started_ns) >= WANT_FRAMES:
                break
            time.sleep(0.1)
        assert client.poll() is None and launch.poll() is None, f"ws_client:\n{client_err.drain()}\nlaunch:\n{err.drain()[-3000:]}"
        client.send_signal(signal.SIGTERM)
        client.wait(timeout=30)
        tally = client_err.drain()
        assert client.returncode == 0, f"ws_client exited {client.returncode}:\n{tally[-2000:]}"
        launch.wait(timeout=FLIGHT_S + 60)
    finally:
        if client is not None and client.poll() is None:
            client.kill()
            client.wait(timeout=10)
        _stop(launch)
        text = err.drain()
        client_out.close()
        out.seek(0)
        summary_text = out.read()
        out.close()
    assert launch.returncode == 0, text[-3000:]
    assert json.loads(summary_text)["view"]["url"] == url

    rows = _Tail(client_path).read()
    schemas = {r["topic"]: r["schema"] for r in rows}
    assert schemas.get("/scene") == "foxglove.SceneUpdate", tally
    assert schemas.get("/poses") == "foxglove.PosesInFrame", tally
    frames = _frames(rows, ids)
    assert frames, f"no complete frame; the client's tally: {tally}"
    # once every agent has a state (the first complete frame), every scene holds all of them
    # (a frame's other messages may be missing: the server drops the oldest for a slow client)
    scenes = [r for r in rows if r["topic"] == "/scene" and r["receive_time_ns"] >= frames[0]["ns"]]
    for r in scenes:
        assert sorted(r["message"]["agents"]) == sorted(ids), r
    flown = [f for f in frames if f["ns"] > started_ns]
    assert len(flown) >= MIN_FRAMES, f"{len(flown)} complete frames of the flight; the client's tally: {tally}"

    recorded = load_recording(str(rec)).agents
    state_at = {i: {} for i in ids}  # agent -> tick -> [position (3,)]
    for i in ids:
        for tick, p in zip(recorded[i].state_ticks, recorded[i].positions_m):
            state_at[i].setdefault(int(tick), []).append([float(c) for c in p])
    for f in frames:
        scene, poses = f["/scene"], f["/poses"]
        assert [e for e in scene["entities"] if e.startswith("agent/")] == [f"agent/{i}" for i in ids]
        assert list(scene["agents"]) == ids
        assert poses["frame_id"] == "world" and len(poses["positions"]) == len(ids)
        ticks = [f[f"/agent/{i}/metrics"]["tick"] for i in ids]
        assert f["/fleet/metrics"]["tick"] == max(ticks)  # the messages grouped belong to one frame
        for k, i in enumerate(ids):
            candidates = state_at[i].get(ticks[k])
            assert candidates, f"{i}: no recorded state of tick {ticks[k]}"
            want = min(candidates, key=lambda c: max(abs(a - b) for a, b in zip(c, poses["positions"][k])))
            for got, what in ((poses["positions"][k], "/poses"), (scene["agents"][i], "/scene cylinder")):
                err_m = max(abs(a - b) for a, b in zip(got, want))
                assert err_m <= TOL_M, f"{i} tick {ticks[k]}: {what} {got} vs recorded {want} ({err_m:.3g} m)"
    first, last = flown[0]["/poses"]["positions"], flown[-1]["/poses"]["positions"]
    moved = max(max(abs(a - b) for a, b in zip(p, q)) for p, q in zip(first, last))
    assert moved > 0.01, f"the agents moved {moved:.3g} m in the {len(flown)} frames of the flight the client got"


def test_b_view_on_a_port_already_bound_exits_4_naming_it():
    """`agentd view` whose WebSocket port is taken exits with status 4 and one stderr line that
    names the port (no traceback)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        r = subprocess.run(agentd_argv("view", "--fleet", "viewtest", "--connect", f"tcp/127.0.0.1:{free_port()}",
                                       "--port", str(port), "--duration", "5"),
                           cwd=ROOT, capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=60)
    assert r.returncode == 4, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert f"127.0.0.1:{port}" in lines[0] and "Traceback" not in r.stderr, r.stderr
    assert r.stdout == ""


def test_c_without_node_or_its_packages_the_client_test_skips_naming_what_to_install(monkeypatch, tmp_path):
    """No node on PATH, or no tests/node/node_modules: a skip whose reason names the install
    step (never a failure)."""
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(pytest.skip.Exception, match=r"`node` is not on PATH.*`make \.venv/\.installed` or `npm ci --prefix tests/node`"):
        _client_or_skip()
    monkeypatch.setattr(shutil, "which", lambda name: "node")
    monkeypatch.setitem(globals(), "NODE_DIR", tmp_path)
    with pytest.raises(pytest.skip.Exception, match=r"tests/node/node_modules: run `make \.venv/\.installed` or `npm ci --prefix tests/node`"):
        _client_or_skip()
