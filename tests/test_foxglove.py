"""Foxglove from every recording: `agentd export --foxglove`, `agentd record --foxglove`.

One real fleet (4 daemon processes, a Zenoh router, the recorder with --foxglove) flies
formation-4-post on a 0.05 s clock (fleetlib.POST_T50) through `agentd launch` (the session fixture
post_t50_flight of tests/conftest.py, shared with tests/test_fleet.py); its recording is exported and every derived
message is decoded with the official schemas: the protobuf descriptors the Foxglove SDK
writes into the file (mcap-protobuf-support's decoder) and the JSON schemas (jsonschema).
The scene's positions are checked against the state messages recorded beside them, and
the closest pair against `agentd replay --report`.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from agentd.tools.export import export_foxglove, layout_path
from agentd.tools.foxglove_scene import EDGE_ALERT, FleetScene, _quat_x_to
from agentd.config.mission import load_mission
from agentd.runtime.recorder import McapRecorder, RecordingError
from agentd.bus.wire import SCHEMA_VERSION, ConfigMsg, StateMsg, config_key, encode, state_key
from fleetlib import POST_T50

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "deploy" / "missions" / "formation-4-post.toml"
pytestmark = pytest.mark.timeout(120)


def _agentd(*args: str, timeout: float = 90.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "agentd.cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def flight(post_t50_flight):
    """A real launched flight recorded with --foxglove (the session's post_t50_flight,
    tests/conftest.py), its launch summary, its replay report and its export."""
    f = post_t50_flight
    assert f["returncode"] == 0, f["stderr"][-2000:]
    d = f["dir"]
    out = d / "export.mcap"
    exp = export_foxglove(f["recording"], out)
    return {"dir": d, "recording": f["recording"], "launch": f["launch"], "export": out, "export_summary": exp,
            "report": json.loads((f["report_dir"] / "metrics.json").read_text())}


def _read(path: Path, topics=None):
    """[(topic, schema name, schema encoding, message encoding, log ns, raw bytes, decoded or None)]"""
    out = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        decoders = {}
        for schema, channel, msg in reader.iter_messages(topics=topics, log_time_order=True):
            dec = None
            if channel.message_encoding == "protobuf":
                key = schema.id
                if key not in decoders:
                    decoders[key] = DecoderFactory().decoder_for("protobuf", schema)
                dec = decoders[key](msg.data)
            out.append((channel.topic, schema.name if schema else "", schema.encoding if schema else "",
                        channel.message_encoding, msg.log_time, msg.data, dec))
    assert summary is not None
    return out


def _schemas(path: Path) -> dict[str, dict]:
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    return {ch.topic: json.loads(s.schemas[ch.schema_id].data) for ch in s.channels.values()
            if ch.message_encoding == "json" and ch.schema_id in s.schemas}


# --------------------------------------------------------------------------- the export


def test_every_derived_message_decodes_with_the_official_schemas(flight):
    msgs = _read(flight["export"])
    schemas = _schemas(flight["export"])
    topics = {m[0] for m in msgs}
    ids = [a.id for a in load_mission(MISSION).agents]
    want = {"/scene", "/scene/static", "/tf", "/poses", "/fleet/metrics", "/log"} | {f"/agent/{i}/metrics" for i in ids}
    assert want <= topics, want - topics
    counts = defaultdict(int)
    for topic, sname, senc, menc, _ns, data, dec in msgs:
        counts[topic] += 1
        if menc == "protobuf":
            assert senc == "protobuf" and sname.startswith("foxglove."), (topic, sname)
            assert dec is not None and type(dec).__name__ == sname.split(".")[-1]
        else:
            assert menc == "json" and senc == "jsonschema"
            jsonschema.validate(json.loads(data), schemas[topic])
    # the plan's tick work and slack come through (wire version 2): every flying tick worked a while, under the deadline
    works = [json.loads(m[5]).get("tick_work_ms") for m in msgs if m[0].startswith("/agent/")]
    flying = [w for w in works if w]
    assert len(flying) > 100 and all(0.0 < w < 1000.0 for w in flying)
    assert all(json.loads(m[5]).get("slack", 0.0) >= 0.0 for m in msgs if m[0].startswith("/agent/"))
    for a in flight["report"]["agents"].values():
        assert a["tick_work_s"]["median"] is not None and 0.0 < a["tick_work_s"]["median"] < 1.0
    frames = flight["export_summary"]["frames"]
    assert counts["/scene"] == counts["/poses"] == counts["/tf"] == counts["/fleet/metrics"] == frames > 50
    # the scene holds every agent with its D-cylinder, and the posts
    last_scene = [m[6] for m in msgs if m[0] == "/scene"][-1]
    ents = {e.id: e for e in last_scene.entities}
    D = load_mission(MISSION).mpc.avoidance.D
    for i in ids:
        cyl = ents[f"agent/{i}"].cylinders[0]
        assert cyl.size.x == pytest.approx(D) and cyl.size.y == pytest.approx(D)
    static = [m[6] for m in msgs if m[0] == "/scene/static"][0]
    posts = {e.id: e for e in static.entities}["posts"].cylinders
    assert len(posts) == len(load_mission(MISSION).mpc.obstacles) >= 1
    assert Path(layout_path(str(flight["export"]))).exists()


def test_scene_positions_are_the_recorded_states(flight):
    """Each scene frame draws every agent at its latest recorded state (log time <= the frame's)."""
    states = defaultdict(list)  # id -> [(log ns, position)]
    with open(flight["recording"], "rb") as f:
        from agentd.bus.wire import decode

        for _s, ch, msg in make_reader(f).iter_messages(log_time_order=True):
            if ch.topic.endswith("/state"):
                m = decode(msg.data, "state")
                states[m.sender].append((msg.log_time, m.position_m))
    checked = 0
    for topic, *_rest, ns, _data, dec in _read(flight["export"], topics=["/scene"]):
        for e in dec.entities:
            if not e.id.startswith("agent/"):
                continue
            aid = e.id.split("/", 1)[1]
            before = [p for t, p in states[aid] if t <= ns]
            assert before, (aid, ns)
            c = e.cylinders[0].pose.position
            assert np.allclose([c.x, c.y, c.z], before[-1], atol=1e-9), (aid, ns)
            checked += 1
    assert checked >= 4 * 50


def test_closest_pair_agrees_with_the_replay_report(flight):
    fleet = [json.loads(m[5]) for m in _read(flight["export"], topics=["/fleet/metrics"])]
    closest = min(x["closest_pair_m"] for x in fleet if x["closest_pair_m"] is not None)
    assert closest == pytest.approx(flight["report"]["fleet"]["min_distance_m"], abs=1e-9)
    # and the error falls to the formation: the launch formed
    assert min(x["formation_error_m"] for x in fleet) <= load_mission(MISSION, list(POST_T50)).sim.formation_tolerance_m


def test_record_foxglove_keeps_the_raw_channels_and_matches_the_export(flight):
    """One file serves both: the raw channels are msgpack with their agentd schemas, as
    without --foxglove, and the derived channels written live equal the export's."""
    with open(flight["recording"], "rb") as f:
        s = make_reader(f).get_summary()
    raw = [ch for ch in s.channels.values() if ch.topic.startswith("dmpc/")]
    assert raw and all(ch.message_encoding == "msgpack" and s.schemas[ch.schema_id].name.startswith("agentd.") for ch in raw)
    live = [json.loads(m[5]) for m in _read(flight["recording"], topics=["/fleet/metrics"])]
    exported = [json.loads(m[5]) for m in _read(flight["export"], topics=["/fleet/metrics"])]
    assert len(live) == len(exported) > 50
    assert [x["tick"] for x in live] == [x["tick"] for x in exported]
    assert max(abs(a["formation_error_m"] - b["formation_error_m"]) for a, b in zip(live, exported)) < 1e-9
    # and exporting the --foxglove recording again with --raw gives a file replay still reads
    again = flight["dir"] / "again.mcap"
    export_foxglove(flight["recording"], again, raw=True)
    from agentd.tools.replay import load_recording

    rec = load_recording(str(again))
    assert set(rec.agents) == {a.id for a in load_mission(MISSION).agents}
    # the report reads the bus traffic only, not the derived channels beside it
    assert not [k for k in load_recording(str(flight["recording"])).message_counts if not k.startswith("dmpc/")]


# --------------------------------------------------------------------------- bad input


def test_export_refuses_bad_files_in_one_line(tmp_path):
    out = tmp_path / "out.mcap"
    junk = tmp_path / "notes.mcap"
    junk.write_text("not an mcap file\n")
    for path, words in ((tmp_path / "missing.mcap", "no such file"), (junk, "not an MCAP")):
        p = _agentd("export", str(path), "--foxglove", str(out), timeout=60)
        assert p.returncode == 2, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and str(path) in lines[0] and "Traceback" not in p.stderr, p.stderr
        assert words.lower() in lines[0].lower(), lines[0]


def test_export_refuses_a_truncated_recording_naming_recover(flight, tmp_path):
    data = flight["recording"].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    p = _agentd("export", str(cut), "--foxglove", str(tmp_path / "o.mcap"), timeout=60)
    assert p.returncode == 2
    line = p.stderr.strip()
    assert len(line.splitlines()) == 1 and str(cut) in line and "agentd recover" in line, line


def test_export_refuses_an_unknown_wire_version(tmp_path):
    m = load_mission(MISSION)
    from agentd.config.mission import mission_to_dict

    path = tmp_path / "v99.mcap"
    here = b"\xa1v" + bytes([SCHEMA_VERSION])  # msgpack: the key "v", then the version (a positive fixint)
    with McapRecorder(str(path)) as rec:
        cfg = encode(ConfigMsg(sender="a1", seq=1, stamp_s=1.0, driver="kinematic", mission=mission_to_dict(m)))
        assert here in cfg
        rec.add(config_key(m.fleet, "a1"), cfg.replace(here, b"\xa1v\x63"), 1_000_000_000)
        st = encode(StateMsg(sender="a1", seq=1, tick=1, stamp_s=1.0, position_m=np.zeros(3), velocity_m_s=np.zeros(3),
                             offset_m=np.zeros(3), mode="idle", controlled=True))
        rec.add(state_key(m.fleet, "a1"), st.replace(here, b"\xa1v\x63"), 1_000_000_001)
    with pytest.raises(RecordingError, match=rf"wire version 99.*reads version {SCHEMA_VERSION}"):
        export_foxglove(path, tmp_path / "o.mcap")
    # the same file with a good mission given: still nothing of this version to draw
    with pytest.raises(RecordingError, match="wire version 99"):
        export_foxglove(path, tmp_path / "o.mcap", mission=m)
    # and the replay report says the same, in one line
    for extra in ((), ("--mission", str(MISSION))):
        p = _agentd("replay", str(path), "--report", str(tmp_path / "r"), *extra, timeout=60)
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
        assert "wire version 99" in p.stderr and str(path) in p.stderr, p.stderr


def test_export_never_overwrites_without_force(flight, tmp_path):
    out = tmp_path / "o.mcap"
    out.write_bytes(b"keep me")
    with pytest.raises(RecordingError, match="--force"):
        export_foxglove(flight["recording"], out)
    assert out.read_bytes() == b"keep me"
    with pytest.raises(RecordingError, match="overwrite the recording"):
        export_foxglove(flight["recording"], flight["recording"], overwrite=True)


# --------------------------------------------------------------------------- the scene's own arithmetic


@pytest.mark.parametrize("v", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (-1, 0, 0), (1, -2, 0.5), (-1, 1e-12, 0)])
def test_the_command_arrow_points_along_the_command(v):
    x, y, z, w = _quat_x_to(np.asarray(v, float))
    q = np.array([x, y, z])
    e = np.array([1.0, 0.0, 0.0])
    rotated = e + 2.0 * np.cross(q, np.cross(q, e) + w * e)  # q e q*, unit quaternion
    assert math.isclose(x * x + y * y + z * z + w * w, 1.0, abs_tol=1e-12)
    assert np.allclose(rotated, np.asarray(v, float) / np.linalg.norm(v), atol=1e-9)


def _state(i: str, tick: int, xy, off=(0.0, 0.0)) -> StateMsg:
    return StateMsg(sender=i, seq=tick, tick=tick, stamp_s=float(tick), position_m=np.array([xy[0], xy[1], 1.0]),
                    velocity_m_s=np.zeros(3), offset_m=np.array([off[0], off[1], 0.0]), mode="flying", controlled=True)


def test_frames_close_on_the_next_tick_with_the_pair_and_the_edges():
    import foxglove.messages as fm

    m = load_mission(MISSION)
    scene = FleetScene(m)
    E = m.mpc.connectivity.E
    a, b = sorted({tuple(sorted((x.id, j))) for x in m.agents for j in x.listens_to})[0]  # an edge of the graph
    ids = [a, b] + [x.id for x in m.agents if x.id not in (a, b)]
    spots = {ids[0]: (0.0, 0.0), ids[1]: (EDGE_ALERT * E + 0.01, 0.0), ids[2]: (0.5, 0.8), ids[3]: (1.2, 0.8)}
    out = []
    for i in ids:
        out += scene.take_state(_state(i, 10, spots[i]), 10_000 + ids.index(i))
    assert not [d for d in out if d.topic.topic == "/scene"]  # tick 10 is not closed yet
    out = scene.take_state(_state(ids[0], 11, spots[ids[0]]), 20_000)
    fleet = [json.loads(d.data) for d in out if d.topic.topic == "/fleet/metrics"]
    assert len(fleet) == 1 and fleet[0]["tick"] == 10 and fleet[0]["agents_heard"] == 4
    assert fleet[0]["closest_pair_m"] == pytest.approx(0.7)
    assert set(fleet[0]["closest_pair"].split("-")) == {ids[2], ids[3]}
    scene_msg = [d for d in out if d.topic.topic == "/scene"][0]
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(fm.SceneUpdate.get_schema().data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("foxglove.SceneUpdate"))
    dec = cls.FromString(scene_msg.data)
    line = [e for e in dec.entities if e.id == "edges"][0].lines[0]
    red = [(line.points[k].x, line.points[k + 1].x) for k in range(0, len(line.points), 2)
           if line.colors[k].r > 0.8 and line.colors[k].g < 0.2]
    assert red == [(0.0, pytest.approx(EDGE_ALERT * E + 0.01))], "the edge beyond EDGE_ALERT * E, and only it, is red"


def test_the_missions_faults_are_logged_at_their_flight_times():
    import dataclasses

    import foxglove.messages as fm
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    from agentd.config.faults import FaultSettings, Outage, Partition

    m = load_mission(MISSION)
    ids = [a.id for a in m.agents]
    m = dataclasses.replace(m, faults=FaultSettings(partitions=(Partition(ids[0], ids[1], 1.0, 0.5),),
                                                    driver_dropouts=(Outage(ids[2], 2.0, 1.0),)))
    scene = FleetScene(m)
    fds = descriptor_pb2.FileDescriptorSet.FromString(fm.Log.get_schema().data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    Log = message_factory.GetMessageClass(pool.FindMessageTypeByName("foxglove.Log"))
    t0 = 5_000_000_000
    logs = []
    for k in range(40):  # 4 s of flight at 0.1 s
        for n, i in enumerate(ids):
            for d in scene.take_state(_state(i, 100 + k, (float(n), 0.0)), t0 + k * 100_000_000 + n):
                if d.topic.topic == "/log":
                    msg = Log.FromString(d.data)
                    logs.append((msg.timestamp.seconds * 10**9 + msg.timestamp.nanos - t0, msg.message))
    faults = [(ns, text) for ns, text in logs if text.startswith("fault")]
    assert [text.split(": ", 1)[1] for _, text in faults] == [
        f"link {ids[0]} - {ids[1]} cut", f"link {ids[0]} - {ids[1]} restored", f"{ids[2]}: driver drops out", f"{ids[2]}: driver back"]
    assert [ns for ns, _ in faults] == [1_000_000_000, 1_500_000_000, 2_000_000_000, 3_000_000_000]


def test_the_shipped_layout_is_the_generated_one():
    from agentd.tools.foxglove_layout import fleet_layout

    shipped = json.loads((ROOT / "deploy" / "foxglove" / "fleet.json").read_text())
    assert shipped == json.loads(fleet_layout()), "regenerate deploy/foxglove/fleet.json from agentd.tools.foxglove_layout.fleet_layout()"
    text = json.dumps(json.loads(fleet_layout(["a1", "a2"])))
    for want in ('"ThreeDee"', '"/scene"', "/fleet/metrics.closest_pair_m", "/agent/a2/metrics.tick_work_ms", '"/log"'):
        assert want in text, want


def test_a_moving_formation_shows_its_path_its_reference_and_the_slots_on_it():
    """hexagon-6-path: the static scene draws the mission's path; each frame the reference
    at the tick counted from the start command (as the daemons count it), its trail, and
    each agent's slot on it (p + R d_i)."""
    import foxglove.messages as fm
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    from agentd.agent.build import formation_path
    from agentd.bus.wire import CmdMsg

    m = load_mission(Path(__file__).resolve().parents[1] / "deploy" / "missions" / "hexagon-6-path.toml")
    scene = FleetScene(m)
    T = m.mpc.controller.T
    start_tick = 1000
    scene.take_cmd(CmdMsg(sender="operator", seq=1, stamp_s=start_tick * T, command="start"), 1)
    k = start_tick + 80  # 3 s after the 5 s hold
    out = []
    for t in (k, k + 1):
        for a in m.agents:
            out += scene.take_state(_state(a.id, t, (0.0, 0.0), a.offset_m[:2]), t * 1000)
    fds = descriptor_pb2.FileDescriptorSet.FromString(fm.SceneUpdate.get_schema().data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("foxglove.SceneUpdate"))
    static = [cls.FromString(d.data) for d in out if d.topic.topic == "/scene/static"]
    assert any(e.id == "path" and len(e.lines[0].points) > 20 for s in static for e in s.entities)
    frame = [cls.FromString(d.data) for d in out if d.topic.topic == "/scene"][0]
    ref = [e for e in frame.entities if e.id == "reference"][0].spheres[0].pose.position
    want = formation_path(m).frame(80, 1)[0][0]
    assert (ref.x, ref.y, ref.z) == pytest.approx(tuple(want))  # 3 m along the first leg
    agent = [e for e in frame.entities if e.id == f"agent/{m.agents[0].id}"][0]
    slot = agent.spheres[0].pose.position
    assert (slot.x, slot.y) == pytest.approx((want[0] + m.agents[0].offset_m[0], want[1] + m.agents[0].offset_m[1]))
    fleet = [json.loads(d.data) for d in out if d.topic.topic == "/fleet/metrics"][0]
    assert fleet["reference_m"] == pytest.approx(list(want)) and fleet["slot_error_rms_m"] > 0
