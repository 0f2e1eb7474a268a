"""`agentd record` and `agentd recover`, with real Zenoh sessions on 127.0.0.1 and real
MCAP files: the recorder runs as a subprocess (`python -m agentd.cli record`), the test's
own session publishes valid wire messages and garbage, and the file is read back with
the mcap library. Every wait polls against a deadline; every process is killed in a
finally block.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from agentd.bus import wire
from agentd.config.mission import load_mission, mission_to_dict
from agentd.runtime.recorder import KINDS, McapRecorder, RecordingError, message_kind, recover
from agentd.bus.transport import open_session, tool_settings
from agentd.bus.wire import (
    CmdMsg,
    ConfigMsg,
    StateMsg,
    StatusMsg,
    cmd_key,
    config_key,
    encode,
    mocap_key,
    state_key,
    status_key,
)

ROOT = Path(__file__).resolve().parents[1]
SWAP2 = ROOT / "deploy" / "missions" / "swap-square-2.toml"
FLEET = "rec-test"
pytestmark = pytest.mark.timeout(60)


# --------------------------------------------------------------------------- helpers


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred, timeout_s: float, what: str, step_s: float = 0.01):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(step_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@pytest.fixture
def bus():
    """The test's own session, listening; yields (session, endpoint)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    s = open_session(tool_settings((), (ep,)), what="test")
    try:
        yield s, ep
    finally:
        s.close()


def agentd(*args: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "agentd.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout_s)


class Recorder:
    """`agentd record` as a subprocess connected to the test's session."""

    def __init__(self, tmp_path: Path, ep: str, name: str = "run.mcap"):
        self.out = tmp_path / name
        self.ready = tmp_path / (name + ".ready")
        argv = [sys.executable, "-m", "agentd.cli", "record", "--fleet", FLEET, "--out", str(self.out),
                "--connect", ep, "--ready-file", str(self.ready), "--quiet"]
        self.proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def wait_listening(self, session) -> None:
        """The ready file is written and our session sees the recorder's subscriber."""
        wait_for(lambda: self.ready.exists() or self.proc.poll() is not None, 20.0, "the recorder's ready file")
        assert self.proc.poll() is None, self.proc.communicate()
        probe = session.declare_publisher(f"dmpc/{FLEET}/**")
        try:
            wait_for(lambda: probe.matching_status.matching, 10.0, "the recorder's subscription")
        finally:
            probe.undeclare()

    def stop(self, sig=signal.SIGTERM, timeout_s: float = 20.0) -> tuple[int, str, str]:
        self.proc.send_signal(sig)
        out, err = self.proc.communicate(timeout=timeout_s)
        return self.proc.returncode, out, err

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate(timeout=10)


def state(agent: str, seq: int, t_s: float) -> StateMsg:
    return StateMsg(sender=agent, seq=seq, tick=100 + seq, stamp_s=t_s, position_m=[seq * 0.01, 0.0, 1.0],
                    velocity_m_s=[1.0, 0.0, 0.0], offset_m=[1.0, 0.0, 0.0], mode="flying", controlled=True,
                    plan_u_m_s=np.ones((10, 3)), predicted_m=np.ones((15, 3)), status="solved", solve_time_s=1e-4,
                    iterations=7)


def sample_messages(t0_s: float) -> dict[str, list[bytes]]:
    """Key -> payloads: N valid messages of each wire type, plus garbage and odd keys."""
    mission = mission_to_dict(load_mission(SWAP2))
    n = 5
    out: dict[str, list[bytes]] = {}
    out[state_key(FLEET, "a1")] = [encode(state("a1", k, t0_s + k * 0.01)) for k in range(n)]
    out[status_key(FLEET, "a2")] = [encode(StatusMsg(sender="a2", seq=k, stamp_s=t0_s + k, mode="idle", driver="kinematic",
                                                     driver_healthy=True, ticks=k, deadline_misses=0, fallbacks=0,
                                                     lag99_s=0.0, age50_s=0.0, age99_s=0.0, links={"a1": (k, 0, k)})) for k in range(n)]
    out[config_key(FLEET, "a2")] = [encode(ConfigMsg(sender="a2", seq=k, stamp_s=t0_s + k, driver="kinematic", mission=mission)) for k in range(n)]
    out[cmd_key(FLEET, "start")] = [encode(CmdMsg(sender="op", seq=k, stamp_s=t0_s + k, command="start")) for k in range(n)]
    out[mocap_key(FLEET, "a1")] = [msgpack.packb({"type": "mocap", "v": wire.SCHEMA_VERSION, "from": "a1", "seq": k, "t": t0_s + k}) for k in range(n)]
    out[wire.truth_key(FLEET, "a1")] = [wire.encode(wire.TruthMsg(sender="a1", seq=k, stamp_s=t0_s + k, position_m=[k, 0.0, 1.0],
                                                                  velocity_m_s=[1.0, 0.0, 0.0], yaw_rad=0.0)) for k in range(n)]
    out[f"dmpc/{FLEET}/agent/a3/state"] = [b"\xc1garbage" + bytes([k]) for k in range(n)]  # not msgpack at all
    out[f"dmpc/{FLEET}/weird/key"] = [msgpack.packb({"t": "soon", "seq": -1}), msgpack.packb([1, 2]), b"", b"\x00", b"x"]
    return out


def publish_all(session, messages: dict[str, list[bytes]]) -> None:
    pubs = {k: session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in messages}
    try:
        for k in range(max(len(v) for v in messages.values())):
            for key, payloads in messages.items():
                if k < len(payloads):
                    pubs[key].put(payloads[k])
    finally:
        for p in pubs.values():
            p.undeclare()


def read_mcap(path: Path):
    """(schemas by name, channels by topic, [(topic, message)] in log-time order, metadata by name)."""
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = [(c.topic, m) for _s, c, m in r.iter_messages(log_time_order=True)]
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    schemas = {s.name: s for s in summary.schemas.values()}
    channels = {c.topic: c for c in summary.channels.values()}
    return schemas, channels, msgs, meta


# --------------------------------------------------------------------------- the recorder process


def test_record_every_message_type_exactly(bus, tmp_path):
    session, ep = bus
    rec = Recorder(tmp_path, ep)
    try:
        rec.wait_listening(session)
        t0_s = time.time()
        messages = sample_messages(t0_s)
        publish_all(session, messages)
        token = session.liveliness().declare_token(f"dmpc/{FLEET}/agent/a9/alive")
        time.sleep(0.3)
        token.undeclare()
        time.sleep(0.5)  # the last samples reach the recorder
        rc, out, err = rec.stop(signal.SIGTERM)
    finally:
        rec.kill()
    assert rc == 0, err
    assert "Traceback" not in err
    schemas, channels, msgs, meta = read_mcap(rec.out)
    alive_topic = f"dmpc/{FLEET}/agent/a9/alive"
    counts: dict[str, int] = {}
    for topic, _m in msgs:
        counts[topic] = counts.get(topic, 0) + 1
    assert counts == {**{k: len(v) for k, v in messages.items()}, alive_topic: 2}
    summary = json.loads(out)
    assert summary["per_key"] == dict(sorted(counts.items()))
    assert summary["messages"] == sum(counts.values()) and summary["dropped"] == 0
    # payloads unchanged, in publishing order per key; publish_time and sequence from the payload
    for key, payloads in messages.items():
        got = [m for t, m in msgs if t == key]
        assert [m.data for m in got] == payloads
        for m in got:
            try:
                d = msgpack.unpackb(m.data)
            except Exception:
                d = None
            t = d.get("t") if isinstance(d, dict) else None
            if isinstance(t, float):
                assert m.publish_time == round(t * 1e9)
                assert m.sequence == d["seq"]
            else:
                assert m.publish_time == m.log_time and m.sequence == 0
    # one schema per type, JSON Schema text, msgpack channels
    expected_kinds = {message_kind(k) for k in counts}
    assert expected_kinds == {"state", "status", "config", "cmd", "mocap", "truth", "alive", "unknown"} == set(KINDS)
    assert set(schemas) == {f"agentd.{k}" for k in expected_kinds}
    for s in schemas.values():
        assert s.encoding == "jsonschema"
        assert json.loads(s.data)["title"] == s.name
    assert all(c.message_encoding == "msgpack" for c in channels.values())
    assert schemas["agentd.unknown"].id == channels[f"dmpc/{FLEET}/weird/key"].schema_id
    assert schemas["agentd.state"].id == channels[f"dmpc/{FLEET}/agent/a3/state"].schema_id  # garbage on a state key
    # liveliness as the synthetic alive topic
    alive = [msgpack.unpackb(m.data) for t, m in msgs if t == alive_topic]
    assert [a["alive"] for a in alive] == [True, False]
    assert all(a["type"] == "alive" and a["v"] == wire.SCHEMA_VERSION and a["from"] == "a9" and abs(a["t"] - t0_s) < 30 for a in alive)
    assert meta["agentd"]["fleet"] == FLEET and int(meta["agentd"]["start_time_ns"]) > 0
    assert meta["agentd.end"]["messages"] == str(sum(counts.values()))
    assert not any(str(tmp_path) in v for m in meta.values() for v in m.values())  # no machine paths in the file


def test_sigkill_then_recover_keeps_all_but_the_last_second(bus, tmp_path):
    session, ep = bus
    rec = Recorder(tmp_path, ep, "killed.mcap")
    sent: list[tuple[float, int]] = []  # (monotonic send time, seq)
    try:
        rec.wait_listening(session)
        pub = session.declare_publisher(state_key(FLEET, "a1"), congestion_control=zenoh.CongestionControl.BLOCK)
        t_end = time.monotonic() + 2.5
        seq = 0
        while time.monotonic() < t_end:  # 200 Hz for 2.5 s
            pub.put(encode(state("a1", seq, time.time())))
            sent.append((time.monotonic(), seq))
            seq += 1
            time.sleep(0.005)
        t_kill = time.monotonic()
        rc, _out, _err = rec.stop(signal.SIGKILL)
        pub.undeclare()
    finally:
        rec.kill()
    assert rc == -signal.SIGKILL
    with open(rec.out, "rb") as f:  # a killed writer leaves no summary: the reader refuses it
        with pytest.raises(Exception):
            r = make_reader(f)
            r.get_summary()
            list(r.iter_messages())
    fixed = tmp_path / "killed.recovered.mcap"
    killed_bytes = os.path.getsize(rec.out)
    proc = agentd("recover", rec.out)  # default output name
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["truncated"] is True and summary["out"] == str(fixed)
    # what is lost is the tail after the last complete record, not the file
    assert isinstance(summary["lost_bytes"], int) and summary["lost_bytes"] < killed_bytes, (summary, killed_bytes)
    _schemas, channels, msgs, _meta = read_mcap(fixed)  # a valid file
    seqs = [msgpack.unpackb(m.data)["seq"] for t, m in msgs if t == state_key(FLEET, "a1")]
    assert summary["messages"] == len(msgs) == len(seqs)
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # nothing invented or repeated
    old = [s for t, s in sent if t < t_kill - 1.0]
    assert old and set(old) <= set(seqs), f"lost {len(set(old) - set(seqs))} messages older than 1 s"


def test_record_needs_an_endpoint_and_a_valid_fleet(tmp_path):
    for args in (["--fleet", FLEET, "--out", tmp_path / "a.mcap"],
                 ["--fleet", "bad/fleet", "--out", tmp_path / "a.mcap", "--listen", f"tcp/127.0.0.1:{free_port()}"],
                 ["--fleet", FLEET, "--out", tmp_path / "no" / "a.mcap", "--listen", f"tcp/127.0.0.1:{free_port()}"],
                 ["--fleet", FLEET, "--out", tmp_path / "a.mcap", "--connect", "nonsense"]):
        proc = agentd("record", *args)
        assert proc.returncode == 2, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


@pytest.mark.parametrize("content", [None, b"", b"not an mcap file at all, just text\n"])
def test_recover_refuses_missing_and_non_mcap_files(tmp_path, content):
    src = tmp_path / "x.mcap"
    if content is not None:
        src.write_bytes(content)
    proc = agentd("recover", src)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and str(src) in lines[0] and "Traceback" not in proc.stderr
    with pytest.raises(RecordingError, match="x.mcap"):
        recover(str(src), str(tmp_path / "y.mcap"))


# --------------------------------------------------------------------------- in process


def test_recorder_counts_overflow_and_reads_headers_tolerantly(tmp_path):
    path = tmp_path / "q.mcap"
    with McapRecorder(str(path), max_queued=50, flush_period_s=0.05) as rec:
        for k in range(5000):
            rec.add("dmpc/f/agent/a1/state", msgpack.packb({"t": 1.5, "seq": k}), 1_000 + k)
        for payload in (msgpack.packb({"t": float("nan"), "seq": 2**40}), msgpack.packb({"t": 1e300, "seq": True}), b"\xc1"):
            rec.add("dmpc/f/x", payload, 7)
    written = rec.counts()
    assert sum(written.values()) + rec.dropped == 5003
    assert rec.dropped > 0  # the queue bound held
    _schemas, _channels, msgs, _meta = read_mcap(path)
    assert len(msgs) == sum(written.values())
    for t, m in msgs:
        if t == "dmpc/f/x":
            assert (m.publish_time, m.sequence) == (7, 0)
        else:
            assert m.publish_time == 1_500_000_000 and m.sequence == msgpack.unpackb(m.data)["seq"]


def test_recover_of_a_complete_file_copies_everything(tmp_path):
    src, dst = tmp_path / "a.mcap", tmp_path / "b.mcap"
    with McapRecorder(str(src), metadata={"fleet": "f"}) as rec:
        for k in range(300):
            rec.add(f"dmpc/f/agent/a{k % 3}/state", encode(state(f"a{k % 3}", k, 10.0 + k)), 10**9 + k)
    out = recover(str(src), str(dst))
    assert out["truncated"] is False and out["lost_bytes"] == 0 and out["messages"] == 300 and out["channels"] == 3
    a, b = read_mcap(src), read_mcap(dst)
    assert [(t, m.data, m.log_time, m.publish_time, m.sequence) for t, m in a[2]] == \
           [(t, m.data, m.log_time, m.publish_time, m.sequence) for t, m in b[2]]
    assert b[3]["agentd"] == {"fleet": "f"}
    with pytest.raises(RecordingError):
        recover(str(src), str(src))


def test_run_record_in_process_stops_on_event(bus, tmp_path):
    from agentd.tools.recording import run_record

    session, ep = bus
    stop = threading.Event()
    result: dict = {}
    ready = tmp_path / "ready"
    th = threading.Thread(target=lambda: result.update(run_record(FLEET, str(tmp_path / "r.mcap"), tool_settings((ep,)),
                                                                  duration_s=30.0, stop=stop, ready_file=str(ready), progress=False)))
    th.start()
    try:
        wait_for(ready.exists, 15.0, "the ready file")
        pub = session.declare_publisher(state_key(FLEET, "a1"))
        wait_for(lambda: pub.matching_status.matching, 10.0, "the subscription")
        for k in range(10):
            pub.put(encode(state("a1", k, time.time())))
        pub.undeclare()
        time.sleep(0.3)
    finally:
        stop.set()
        th.join(timeout=20)
    assert not th.is_alive()
    assert result["per_key"] == {state_key(FLEET, "a1"): 10} and result["duration_s"] < 30
    assert os.path.getsize(result["out"]) > 0
