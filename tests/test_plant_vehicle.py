"""Simulated vehicles outside their daemons (`agentd emulate plant`: one per process;
`agentd emulate plants`: many in one process, what `agentd launch` starts; both
sim/emulators/plant_vehicle.py) and the driver that speaks to them (drivers/plant_link.py): real
processes, real UDP on 127.0.0.1, real Zenoh (the ground truth on
dmpc/<fleet>/truth/<id>), free ports. Every wait is bounded and every process started is
stopped in a ``finally``."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from agentd.bus import wire
from agentd.tools.launch import free_port, free_udp_port
from agentd.config.machine import write_machine_file
from agentd.bus.transport import open_session, tool_settings
from drivers import plant_link_proto as proto
from drivers.base import DriverError
from drivers.plant_link import PlantLink
from fleetlib import ROOT, Proc, agentd_argv, wait_for

pytestmark = pytest.mark.timeout(120)

FLEET = "vt"

# Two agents on a 0.05 s clock: a1 (controlled, flown through its vehicle process) closes
# a 3 m gap to the anchor a2 at about |u|max = 0.5 m/s.
TWO_AGENTS = f"""
[mission]
name = "vehicle-two"
fleet = "{FLEET}"

[controller]
T = 0.05
Hp = 15
Hu = 10
beta = 1000.0
gamma = 75.0
u_min = -0.5
u_max = 0.5

[avoidance]
D = 0.5

[[agents]]
id = "a1"
start = [0.0, 0.0, 1.0]
offset = [0.0, 0.0, 0.0]
listens_to = ["a2"]

[[agents]]
id = "a2"
start = [4.0, 0.0, 1.0]
offset = [1.0, 0.0, 0.0]
listens_to = []
controlled = false
"""


# --------------------------------------------------------------------------- helpers


class Truth:
    """A peer session listening on a free port (the vehicles connect to it) that keeps
    every TruthMsg of the fleet: (receive time, message)."""

    def __init__(self):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.session = open_session(tool_settings((), listen=[self.endpoint]), what="test truth")
        self._lock = threading.Lock()
        self.samples: dict[str, list[wire.TruthMsg]] = {}
        self.drops = 0
        self._sub = self.session.declare_subscriber(f"dmpc/{FLEET}/truth/*", self._on)

    def _on(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            msg = wire.decode(sample.payload.to_bytes(), "truth", key.rsplit("/", 1)[1])
        except wire.WireError:
            self.drops += 1
            return
        with self._lock:
            self.samples.setdefault(msg.sender, []).append(msg)

    def of(self, agent: str) -> list[wire.TruthMsg]:
        with self._lock:
            return list(self.samples.get(agent, []))

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


@pytest.fixture
def truth():
    t = Truth()
    yield t
    t.close()


@pytest.fixture
def procs():
    started: list[Proc] = []
    yield started
    for p in reversed(started):  # the daemons before their vehicles
        p.stop(10.0)


def start_vehicle(procs: list, tmp: Path, name: str, *flags: str, port: int | None = None,
                  truth: Truth | None = None) -> tuple[Proc, int]:
    """`agentd emulate plant` on a free UDP port; returns once its ready file is written."""
    port = port or free_udp_port()
    ready = tmp / f"{name}.ready"
    argv = agentd_argv("emulate", "plant", "--port", str(port), *flags, "--ready-file", str(ready))
    if truth is not None:
        argv += ["--fleet", FLEET, "--id", name, "--connect", truth.endpoint]
    p = Proc(f"vehicle {name}", argv, tmp / f"vehicle-{name}.log")
    procs.append(p)
    wait_for(lambda: ready.exists() or not p.alive(), 20, f"vehicle {name} up")
    assert p.alive(), p.text()
    return p, port


def start_host(procs: list, tmp: Path, vehicles: list[dict], truth: Truth | None = None) -> tuple[Proc, dict]:
    """`agentd emulate plants` serving ``vehicles`` (spec entries); returns once its ready
    file is written, with that file's contents."""
    spec, ready = tmp / "vehicles.json", tmp / "host.ready"
    spec.write_text(json.dumps(vehicles))
    argv = agentd_argv("emulate", "plants", "--spec", str(spec), "--ready-file", str(ready))
    if truth is not None:
        argv += ["--fleet", FLEET, "--connect", truth.endpoint]
    p = Proc("vehicles", argv, tmp / "vehicles.log")
    procs.append(p)
    wait_for(lambda: ready.exists() or not p.alive(), 20, "the vehicle host up")
    assert p.alive(), p.text()
    return p, json.loads(ready.read_text())


def stop_summary(p: Proc) -> dict:
    """SIGTERM; the one-line JSON summary it prints last."""
    assert p.stop(10.0) == 0, p.text()
    return json.loads(p.text().strip().splitlines()[-1])


def rate_hz(samples: list[wire.TruthMsg], t0: float, t1: float) -> float:
    st = [m.stamp_s for m in samples if t0 <= m.stamp_s <= t1]
    return (len(st) - 1) / (st[-1] - st[0]) if len(st) > 2 else 0.0


# --------------------------------------------------------------------------- the codec


def test_codec_round_trips_and_names_what_is_wrong():
    c = proto.decode_command(proto.encode_command("vel", 7, 99, 12.5, [0.5, -1.0, 0.25], 0.1))
    assert (c.kind, c.seq, c.sid, c.t_s, c.yaw_rate_rad_s) == ("vel", 7, 99, 12.5, 0.1)
    assert c.velocity_world_m_s.tolist() == [0.5, -1.0, 0.25]
    assert proto.decode_command(proto.encode_command("land", 8, 99, 13.0)).kind == "land"
    s = proto.decode_state(proto.encode_state(3, 1.5, [1, 2, 3], [0, 0, -0.5], 0.2, landed=False, landing=True, ack=8,
                                              vid=5, plant="dynamic", command_timeout_s=0.5, timeouts=1))
    assert s.position_m.tolist() == [1, 2, 3] and s.landing and not s.landed and s.ack == 8 and s.plant == "dynamic"

    good = {"v": 1, "type": "vel", "seq": 1, "sid": 2, "t": 1.0, "vel": [0.0, 0.0, 0.0], "yr": 0.0}
    bad = {
        b"\xc1": "not_msgpack", msgpack.packb([1, 2]): "not_a_map", msgpack.packb({**good, "v": 2}): "version",
        msgpack.packb({**good, "type": "warp"}): "unknown_type", msgpack.packb({**good, "seq": -1}): "bad_seq",
        msgpack.packb({**good, "seq": True}): "bad_seq", msgpack.packb({**good, "t": float("nan")}): "bad_t",
        msgpack.packb({**good, "vel": [0.0, float("inf"), 0.0]}): "bad_vel",
        msgpack.packb({**good, "vel": [0.0, 0.0]}): "bad_vel", msgpack.packb({**good, "vel": [51.0, 0.0, 0.0]}): "bad_vel",
        msgpack.packb({**good, "yr": "fast"}): "bad_yr", msgpack.packb({k: v for k, v in good.items() if k != "sid"}): "bad_sid",
        bytes(600): "too_long",
    }
    for data, reason in bad.items():
        with pytest.raises(proto.LinkError) as e:
            proto.decode_command(data)
        assert e.value.reason == reason, (data[:40], e.value)
    with pytest.raises(proto.LinkError, match="unknown_type"):
        proto.decode_state(proto.encode_command("ping", 1, 2, 3.0))  # a command is no state


def test_machine_keys_are_validated_naming_the_dotted_key(tmp_path):
    from agentd.config.machine import MachineError, load_machine

    mission = tmp_path / "two.toml"
    mission.write_text(TWO_AGENTS)
    cfg = tmp_path / "a1.toml"
    write_machine_file(cfg, mission_path=mission, agent_id="a1", driver="dynamic",
                       driver_tables={"dynamic": {"vehicle_link": "udp/127.0.0.1:5555", "vehicle": "bebop2"}})
    got = load_machine(cfg).driver_settings["dynamic"]
    assert (got.vehicle_link, got.connect_timeout_s, got.vehicle) == ("udp/127.0.0.1:5555", 5.0, "bebop2")
    for driver, over, key in (("kinematic", "driver.kinematic.vehicle_link=tcp/127.0.0.1:5555", "driver.kinematic.vehicle_link"),
                              ("rotorpy", "driver.rotorpy.vehicle_link=udp/127.0.0.1:0", "driver.rotorpy.vehicle_link"),
                              ("dynamic", "driver.dynamic.connect_timeout_s=0", "driver.dynamic.connect_timeout_s"),
                              ("dynamic", "driver.dynamic.state_file=x.json", "driver.dynamic.state_file")):
        with pytest.raises(MachineError) as e:
            load_machine(cfg, driver=driver, overrides=[over, f"driver.{driver}.vehicle_link=udp/127.0.0.1:5555"]
                         if "vehicle_link" not in over else [over])
        assert e.value.key == key, (over, e.value)


# --------------------------------------------------------------------------- the vehicle process


def test_vehicle_follows_commands_then_flies_on_until_its_timeout_then_brakes(tmp_path, procs, truth):
    """The driver's commands are flown; after the last one the vehicle flies on for its
    command timeout (0.5 s) and then stops, as the truth stream over Zenoh shows (>= 100 Hz
    received)."""
    p, port = start_vehicle(procs, tmp_path, "a1", "--start", "0,0,1", "--command-timeout", "0.5", truth=truth)
    link = PlantLink("kinematic", f"udp/127.0.0.1:{port}", connect_timeout_s=5.0)
    link.start()
    try:
        assert np.allclose(link.state().position_m, [0, 0, 1]) and link.state().healthy
        wait_for(lambda: len(truth.of("a1")) > 10, 10, "the truth stream")
        t_cmd0 = time.time()
        while time.time() - t_cmd0 < 0.6:
            link.send_velocity([0.5, -0.25, 0.0])
            time.sleep(0.02)
        t_last = time.time()
        link.send_velocity([0.5, -0.25, 0.0])
        vs = link.state()
        assert np.allclose(vs.velocity_m_s, [0.5, -0.25, 0.0]) and vs.position_m[0] > 0.2
        time.sleep(1.2)
        st = link.state()
        assert np.allclose(st.velocity_m_s, 0.0) and st.healthy and st.flying
    finally:
        link.close()
    samples = truth.of("a1")
    after = [m for m in samples if m.stamp_s > t_last]
    moving = [m.stamp_s - t_last for m in after if np.linalg.norm(m.velocity_m_s) > 1e-6]
    stopped = [m.stamp_s - t_last for m in after if np.linalg.norm(m.velocity_m_s) <= 1e-6]
    assert moving and stopped, "no truth after the last command"
    assert 0.45 <= max(moving) <= 0.52, max(moving)  # flew on for its timeout ...
    assert 0.48 <= min(stopped) <= 0.55, min(stopped)  # ... then braked (sent a moment before t_last's stamp)
    assert min(stopped) > max(moving)
    held = [m.position_m for m in after if m.stamp_s - t_last > 0.6]
    assert np.allclose(held[0], held[-1]), "it drifted after braking"
    assert held[-1][0] == pytest.approx(0.5 * (t_last - t_cmd0 + 0.5), abs=0.08)
    assert rate_hz(samples, t_cmd0, t_last + 1.1) >= 99.0
    s = stop_summary(p)
    assert s["failsafes"] == 1 and s["counters"]["setpoints"] >= 25 and s["truth"]["errors"] == 0
    assert s["truth"]["published"] >= len(samples) > 100
    assert "no velocity command for 0.50 s: braking" in p.text()


def test_the_link_reads_what_queued_keeps_the_newest_and_ages_it_from_its_arrival():
    """The driver reads its socket when asked (and every KEEPALIVE_S), not on every datagram:
    a burst of states, with a bad datagram in it, is read at once, the newest counts and the
    bad one is counted. A state's age runs from its arrival, not from its reading: a state
    that arrived 0.7 s before the socket could be read is already too old (Linux's kernel
    stamps; a vehicle here is a plain UDP socket on 127.0.0.1)."""
    from drivers.plant_link import LINK_TIMEOUT_S

    veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    veh.bind(("127.0.0.1", 0))
    veh.settimeout(5.0)
    link = PlantLink("kinematic", f"udp/127.0.0.1:{veh.getsockname()[1]}", connect_timeout_s=5.0)
    starter = threading.Thread(target=link.start)
    starter.start()
    try:
        hello, addr = veh.recvfrom(2048)
        assert proto.decode_command(hello).kind == "hello"

        def send(seq: int, x: float) -> None:
            veh.sendto(proto.encode_state(seq, time.time(), [x, 0.0, 1.0], [0.0, 0.0, 0.0], 0.0, landed=False,
                                          landing=False, ack=-1, vid=7, plant="kinematic", command_timeout_s=0.5,
                                          timeouts=0), addr)

        send(1, 0.0)
        starter.join(5.0)
        assert not starter.is_alive()
        for k in range(2, 52):
            send(k, 0.01 * k)
            if k == 30:
                veh.sendto(b"\xc1 not msgpack", addr)
        time.sleep(0.05)
        st = link.state()
        assert st.healthy and st.position_m[0] == pytest.approx(0.51)
        assert link.counters["states"] == 51 and link.drops == {"not_msgpack": 1}
        if sys.platform == "linux":
            with link._rx_lock:  # white-box: no read for 0.7 s, as in a process starved of the CPU
                send(52, 0.6)
                time.sleep(LINK_TIMEOUT_S + 0.2)
            st = link.state()
            assert st.position_m[0] == pytest.approx(0.6) and not st.healthy, st.detail
        t_last = time.monotonic()
        send(53, 0.7)
        wait_for(lambda: link.state().position_m[0] == pytest.approx(0.7), 1.0, "the newest state")
        assert link.state().healthy
        wait_for(lambda: not link.state().healthy, 2.0, "the link timeout")
        assert time.monotonic() - t_last == pytest.approx(LINK_TIMEOUT_S, abs=0.15)
    finally:
        link.close()
        starter.join(5.0)
        veh.close()


def test_land_descends_at_the_landing_speed_and_stays_landed(tmp_path, procs):
    from drivers.plant_driver import LAND_SPEED_M_S

    p, port = start_vehicle(procs, tmp_path, "a1", "--start", "1,2,0.6")
    link = PlantLink("kinematic", f"udp/127.0.0.1:{port}")
    link.start()
    try:
        link.land()
        t0 = time.time()
        time.sleep(0.4)
        vs = link.state()
        assert vs.detail == "landing" and vs.velocity_m_s.tolist() == [0.0, 0.0, -LAND_SPEED_M_S]
        assert vs.position_m[2] == pytest.approx(0.6 - LAND_SPEED_M_S * (vs.stamp_s - t0), abs=0.03)
        wait_for(lambda: not link.state().flying, 3.0, "the touchdown")
        assert time.time() - t0 == pytest.approx(0.6 / LAND_SPEED_M_S, abs=0.15)
        assert link.state().position_m[2] <= 0.02 and link.state().detail == "landed"
        for _ in range(10):
            link.send_velocity([0.0, 0.0, 1.0])  # landed stays landed
            time.sleep(0.02)
        assert link.state().position_m[2] <= 0.02 and not link.state().flying
    finally:
        link.close()
    s = stop_summary(p)
    assert s["phase"] == "landed" and s["counters"]["lands"] >= 1


def test_malformed_datagrams_are_dropped_and_counted(tmp_path, procs):
    p, port = start_vehicle(procs, tmp_path, "a1", "--start", "0,0,1")
    good = {"v": 1, "type": "vel", "seq": 1, "sid": 7, "t": time.time(), "vel": [1.0, 0.0, 0.0], "yr": 0.0}
    garbage = [b"", b"\xc1\xc1", b"\xff" * 2000, msgpack.packb([1, 2, 3]), msgpack.packb({**good, "v": 9}),
               msgpack.packb({**good, "type": "fly"}), msgpack.packb({**good, "vel": [float("nan"), 0.0, 0.0]}),
               msgpack.packb({**good, "vel": [1.0, 0.0]}), msgpack.packb({**good, "vel": [1e6, 0.0, 0.0]}),
               msgpack.packb({**good, "seq": "x"}), msgpack.packb({**good, "yr": float("inf")})]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(2.0)
        for g in garbage:
            s.sendto(g, ("127.0.0.1", port))
        s.sendto(msgpack.packb({"v": 1, "type": "hello", "seq": 2, "sid": 7, "t": time.time()}), ("127.0.0.1", port))
        reply = proto.decode_state(s.recv(4096))  # the vehicle still answers, and has flown nothing
        assert np.allclose(reply.position_m, [0, 0, 1]) and reply.ack == -1
        s.sendto(msgpack.packb({**good, "seq": 3}), ("127.0.0.1", port))
        s.sendto(msgpack.packb({**good, "seq": 3, "vel": [-1.0, 0.0, 0.0]}), ("127.0.0.1", port))  # a repeat: old
        time.sleep(0.3)
        while True:
            st = proto.decode_state(s.recv(4096))
            if st.ack == 3 and st.position_m[0] > 0.2:
                break
    summary = stop_summary(p)
    bad = summary["bad_datagrams"]
    assert sum(bad.values()) == len(garbage), bad
    assert bad["not_msgpack"] >= 2 and bad["too_long"] == 1 and bad["bad_vel"] == 3 and bad["version"] == 1, bad
    assert summary["counters"]["old_seq"] == 1 and summary["counters"]["setpoints"] == 1
    assert summary["counters"]["apply_errors"] == 0


def test_bad_inputs_fail_at_once_in_one_line(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        t0 = time.monotonic()
        r = subprocess.run(agentd_argv("emulate", "plant", "--port", str(port), "--start", "0,0,1"), cwd=ROOT,
                           capture_output=True, text=True, timeout=30)
        assert r.returncode == 2 and time.monotonic() - t0 < 10
        assert r.stderr.count("\n") == 1 and f"udp/127.0.0.1:{port}" in r.stderr, r.stderr
    for flags, want in ((["--start", "0,0"], "--start"), (["--start", "0,0,nan"], "--start"),
                        (["--start", "0,0,1", "--truth-rate", "0"], "--truth-rate"),
                        (["--start", "0,0,1", "--fleet", FLEET], "go together"),
                        (["--start", "0,0,1", "--plant", "dynamic", "--rate", "5"], "--rate"),
                        (["--start", "0,0,1", "--command-timeout", "-1"], "--command-timeout"),
                        (["--start", "0,0,1", "--state-rate", "10"], "--state-rate")):
        r = subprocess.run(agentd_argv("emulate", "plant", "--port", "0", *flags), cwd=ROOT, capture_output=True,
                           text=True, timeout=30)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and want in r.stderr, (flags, r.stderr)

    r = subprocess.run(agentd_argv("launch", str(ROOT / "deploy" / "missions" / "formation-4-post.toml"), "--driver",
                                   "mavlink", "--in-process-plant"), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--in-process-plant is for the simulated plants' drivers" in r.stderr, r.stderr

    # nobody at the endpoint: the driver gives up within its connect timeout, naming it
    port = free_udp_port()
    link = PlantLink("kinematic", f"udp/127.0.0.1:{port}", connect_timeout_s=0.5)
    t0 = time.monotonic()
    with pytest.raises(DriverError, match=rf"no vehicle process answers at udp/127\.0\.0\.1:{port} within 0\.5 s"):
        link.start()
    assert time.monotonic() - t0 < 1.5
    link.close()  # idempotent after a failed start


def test_a_daemon_without_its_vehicle_process_stops_in_one_line(tmp_path):
    mission = tmp_path / "two.toml"
    mission.write_text(TWO_AGENTS)
    port = free_udp_port()
    cfg = tmp_path / "a1.toml"
    write_machine_file(cfg, mission_path=mission, agent_id="a1",
                       driver_tables={"kinematic": {"vehicle_link": f"udp/127.0.0.1:{port}", "connect_timeout_s": 1.0}})
    t0 = time.monotonic()
    r = subprocess.run(agentd_argv("run", "--config", str(cfg)), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1, r.stderr[-2000:]
    last = r.stderr.strip().splitlines()[-1]
    assert last == f"agentd run: error: kinematic: no vehicle process answers at udp/127.0.0.1:{port} within 1 s", last
    assert time.monotonic() - t0 < 20


def test_a_sigkilled_daemon_leaves_its_vehicle_flying_on_its_last_command(tmp_path, procs, truth):
    """a1's daemon (`agentd run`, its machine file's vehicle_link at a vehicle process)
    flies towards the anchor a2 and is SIGKILLed on the way: the vehicle flies on at its
    last command for its 0.5 s timeout, then hovers, as its ground truth shows."""
    mission = tmp_path / "two.toml"
    mission.write_text(TWO_AGENTS)
    veh, port = start_vehicle(procs, tmp_path, "a1", "--start", "0,0,1", "--command-timeout", "0.5", truth=truth)
    links = {"a1": {"kinematic": {"vehicle_link": f"udp/127.0.0.1:{port}"}}, "a2": None}
    daemons = {}
    for a in ("a1", "a2"):
        cfg = tmp_path / f"{a}.toml"
        write_machine_file(cfg, mission_path=mission, agent_id=a, connect=(truth.endpoint,), mode="client",
                           daemon={"start": "now"}, log={"level": "info"}, driver_tables=links[a])
        daemons[a] = Proc(a, agentd_argv("run", "--config", str(cfg)), tmp_path / f"{a}.log")
        procs.append(daemons[a])

    def speed() -> float:
        s = truth.of("a1")
        return float(np.linalg.norm(s[-1].velocity_m_s)) if s else 0.0

    wait_for(lambda: speed() > 0.3 or not daemons["a1"].alive(), 30, "a1 flying towards a2")
    assert daemons["a1"].alive(), daemons["a1"].text()[-3000:]
    time.sleep(0.3)
    t_kill = time.time()
    daemons["a1"].kill()
    v_before = truth.of("a1")[-1].velocity_m_s
    time.sleep(1.0)
    assert veh.alive()
    after = [m for m in truth.of("a1") if m.stamp_s > t_kill]
    moving = [m for m in after if np.linalg.norm(m.velocity_m_s) > 1e-6]
    stopped = [m for m in after if np.linalg.norm(m.velocity_m_s) <= 1e-6]
    assert moving and stopped
    # the last command reached the vehicle within one tick (T = 0.05 s) before the kill
    assert 0.5 - 0.05 - 0.03 <= moving[-1].stamp_s - t_kill <= 0.5 + 0.01, moving[-1].stamp_s - t_kill
    assert min(m.stamp_s for m in stopped) > moving[-1].stamp_s
    for m in moving:  # on the last command all along
        assert np.allclose(m.velocity_m_s, moving[0].velocity_m_s) and np.linalg.norm(m.velocity_m_s - v_before) < 0.1
    assert np.allclose(stopped[0].position_m, stopped[-1].position_m)
    assert rate_hz(after, t_kill, t_kill + 0.9) >= 99.0
    assert "no velocity command for 0.50 s: braking" in veh.text()
    assert daemons["a2"].alive()
    s = stop_summary(veh)
    assert s["failsafes"] == 1 and s["phase"] == "flying"


# --------------------------------------------------------------------------- many vehicles in one process

#: a driver in a process of its own, flying one vehicle at argv[2] m/s east on a 0.02 s clock until it is killed
DRIVER_SCRIPT = """
import sys, time
from drivers.plant_link import PlantLink
link = PlantLink("kinematic", sys.argv[1], connect_timeout_s=5.0)
link.start()
print("flying", flush=True)
deadline = time.monotonic() + 60.0
while time.monotonic() < deadline:
    link.send_velocity([float(sys.argv[2]), 0.0, 0.0])
    time.sleep(0.02)
"""


def test_a_host_of_three_vehicles_flies_each_on_its_own_commands(tmp_path, procs, truth):
    """One `agentd emulate plants` process, three vehicles, each at its own UDP port with
    its own driver: each flies its own commands, the truth of every one comes at >= 90 Hz,
    and when one driver's process is SIGKILLed its vehicle flies on at the last command
    for its own timeout (0.5 s) and brakes, while the other two fly on, unaffected."""
    names = ("h1", "h2", "h3")
    host, ready = start_host(procs, tmp_path, [{"id": n, "port": 0, "start_enu_m": [2.0 * k, 0.0, 1.0],
                                                "command_timeout_s": 0.5} for k, n in enumerate(names)], truth)
    eps = {n: ready["vehicles"][n]["endpoint"] for n in names}
    assert len(set(eps.values())) == 3 and all(ready["vehicles"][n]["truth"] == f"dmpc/{FLEET}/truth/{n}" for n in names)
    # h2's driver: a process of its own, SIGKILLed below; h1 and h3: this test's, at their own velocities
    drv = Proc("driver h2", [sys.executable, "-c", DRIVER_SCRIPT, eps["h2"], "0.4"], tmp_path / "driver-h2.log")
    procs.append(drv)
    own = {"h1": [0.0, 0.3, 0.0], "h3": [-0.2, 0.0, 0.1]}
    links = {n: PlantLink("kinematic", eps[n], connect_timeout_s=5.0) for n in own}
    stop = threading.Event()

    def fly() -> None:
        while not stop.wait(0.02):
            for n, link in links.items():
                link.send_velocity(own[n])

    flier = threading.Thread(target=fly, daemon=True)
    try:
        for link in links.values():
            link.start()
        flier.start()
        wait_for(lambda: "flying" in drv.text() or not drv.alive(), 20, "h2's driver flying")
        assert drv.alive(), drv.text()
        time.sleep(0.8)
        for n, link in links.items():
            assert np.allclose(link.state().velocity_m_s, own[n]), (n, link.state())
        assert np.allclose(truth.of("h2")[-1].velocity_m_s, [0.4, 0.0, 0.0])
        t_kill = time.time()
        drv.kill()
        time.sleep(1.0)
        for n, link in links.items():  # unaffected: still on their own commands
            assert np.allclose(link.state().velocity_m_s, own[n]) and link.state().healthy, (n, link.state())
        t_end = time.time()
        s = stop_summary(host)  # while h1 and h3 are still commanded
    finally:
        stop.set()
        if flier.is_alive():
            flier.join(timeout=2.0)
        for link in links.values():
            link.close()
    after = [m for m in truth.of("h2") if m.stamp_s > t_kill]
    moving = [m.stamp_s - t_kill for m in after if np.linalg.norm(m.velocity_m_s) > 1e-6]
    stopped = [m for m in after if np.linalg.norm(m.velocity_m_s) <= 1e-6]
    assert moving and stopped, "h2: no truth after the kill"
    assert 0.5 - 0.1 <= max(moving) <= 0.5 + 0.02, max(moving)  # its last command (<= 0.02 s before the kill) + 0.5 s
    assert min(m.stamp_s for m in stopped) - t_kill > max(moving) and np.allclose(stopped[0].position_m, stopped[-1].position_m)
    for n in names:
        samples = truth.of(n)
        assert rate_hz(samples, t_kill - 0.8, t_end) >= 90.0, (n, rate_hz(samples, t_kill - 0.8, t_end))
        if n in own:  # flew straight on its own command all along
            window = [m for m in samples if t_kill - 0.5 <= m.stamp_s <= t_end]
            assert all(np.allclose(m.velocity_m_s, own[n]) for m in window), n
    v = s["vehicles"]
    assert s["emulator"] == "plants" and sorted(v) == sorted(names)
    assert (v["h1"]["failsafes"], v["h2"]["failsafes"], v["h3"]["failsafes"]) == (0, 1, 0), v
    assert all(v[n]["truth"]["errors"] == 0 and v[n]["counters"]["setpoints"] > 25 and v[n]["endpoint"] == eps[n] for n in names)
    assert s["steps"] > 0 and s["nice"] in (-5, None)  # weighed like 3 processes where allowed
    assert "agentd.driver.kinematic.h2: no velocity command for 0.50 s: braking" in host.text()
    assert "kinematic.h1: no velocity" not in host.text() and "kinematic.h3: no velocity" not in host.text()


def test_a_host_fails_at_once_in_one_line_naming_the_vehicle(tmp_path):
    """A port in use, a malformed spec: exit 2 before anything flies, one line on stderr
    naming the vehicle and the endpoint or the field; no other vehicle is left bound."""
    from sim.emulators.plant_vehicle import InvalidVehicleSettings, vehicles_from_spec

    ok = {"id": "a", "port": 0, "start_enu_m": [0, 0, 1]}
    for spec, want in (({}, "non-empty JSON list"), ([], "non-empty JSON list"), ([ok, 3], "vehicle 2: must be an object"),
                       ([{**ok, "tua_s": 0.1}], "vehicle 1 (a): unknown key 'tua_s'"),
                       ([{"id": "a", "port": 0}], "vehicle 1 (a): start_enu_m: required"),
                       ([ok, {**ok, "port": 5}], "vehicle 2 (a): id: 'a' twice"),
                       ([{**ok, "id": "-x"}], "vehicle 1 (-x): id: must be"),
                       ([{**ok, "port": 7000}, {**ok, "id": "b", "port": 7000}], "vehicle 2 (b): port: 7000 is also vehicle a's"),
                       ([ok, {**ok, "id": "b", "plant": "warp"}], "vehicle 2 (b): plant: must be"),
                       ([{**ok, "start_enu_m": [0, "x", 1]}], "vehicle 1 (a): start_enu_m: must be 3 finite numbers"),
                       ([{**ok, "command_timeout_s": -1}], "vehicle 1 (a): command_timeout_s:")):
        with pytest.raises(InvalidVehicleSettings) as e:
            vehicles_from_spec(spec, "s.json")
        assert str(e.value).startswith("s.json: ") and want in str(e.value) and "\n" not in str(e.value), (spec, e.value)

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        first = free_udp_port()
        spec = tmp_path / "busy.json"
        spec.write_text(json.dumps([{**ok, "port": first}, {**ok, "id": "b", "port": port}]))
        t0 = time.monotonic()
        r = subprocess.run(agentd_argv("emulate", "plants", "--spec", str(spec)), cwd=ROOT, capture_output=True,
                           text=True, timeout=30)
        assert r.returncode == 2 and time.monotonic() - t0 < 10
        assert r.stderr.count("\n") == 1 and f"vehicle b: cannot bind udp/127.0.0.1:{port}" in r.stderr, r.stderr
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as again:  # the first vehicle's port was let go
        again.bind(("127.0.0.1", first))
    bad = tmp_path / "bad.json"
    bad.write_text('[{"id": "a", "port": 0, "start_enu_m": [0, 0, 1],}]')
    for flags, want in ((["--spec", str(bad)], f"{bad}: not JSON"), (["--spec", str(tmp_path / "none.json")], "cannot read"),
                        (["--spec", str(spec), "--fleet", FLEET], "--fleet and --connect go together")):
        r = subprocess.run(agentd_argv("emulate", "plants", *flags), cwd=ROOT, capture_output=True, text=True, timeout=30)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and want in r.stderr, (flags, r.stderr)


def test_px4_and_bebop_emulators_publish_their_ground_truth(tmp_path, procs, truth):
    """`agentd emulate px4|bebop --fleet F --id ID --connect EP`: ground truth at >= 100 Hz."""
    ready = {}
    for name, argv in (("p1", ["px4", "--sysid", "1", "--port", str(free_udp_port()), "--start", "1,2,0"]),
                       ("b1", ["bebop", "--port", "0", "--start=-1,0,0"])):
        ready[name] = tmp_path / f"{name}.ready"
        procs.append(Proc(name, agentd_argv("emulate", *argv, "--fleet", FLEET, "--id", name, "--connect",
                                            truth.endpoint, "--ready-file", str(ready[name])), tmp_path / f"{name}.log"))
    for name, proc in zip(ready, procs):
        wait_for(lambda: ready[name].exists() or not proc.alive(), 20, f"{name} up")
        assert proc.alive(), proc.text()
        assert json.loads(ready[name].read_text())["truth"] == f"dmpc/{FLEET}/truth/{name}"
    t0 = time.time()
    wait_for(lambda: all(len(truth.of(n)) > 120 for n in ready), 10, "1.2 s of truth from both")
    for name, start in (("p1", [1, 2, 0]), ("b1", [-1, 0, 0])):
        s = truth.of(name)
        assert np.allclose(s[-1].position_m, start, atol=1e-6) and all(math.isfinite(m.yaw_rad) for m in s)
        assert rate_hz(s, t0, time.time()) >= 99.0, name
    for proc in procs:
        summary = json.loads(proc.text().strip().splitlines()[-1]) if proc.stop(10.0) == 0 else None
        assert summary and summary["truth"]["errors"] == 0 and summary["truth"]["published"] > 100, proc.text()[-2000:]


@pytest.mark.slow
def test_launch_flies_separate_vehicles_and_a_killed_daemon_takes_its_vehicle_over_again(tmp_path):
    """`agentd launch` (the default: one `agentd emulate plants` for all the agents): the
    machine files point at the vehicles and keep no state file; a1's daemon is SIGKILLed on
    the way, its vehicle brakes on its own timeout, the restarted daemon takes it over where
    it is (a new driver session) and the fleet forms."""
    mission = tmp_path / "two.toml"
    mission.write_text(TWO_AGENTS.replace("start = [4.0, 0.0, 1.0]", "start = [3.0, 0.0, 1.0]"))
    work = tmp_path / "work"
    r = subprocess.run(agentd_argv("launch", str(mission), "--until-formation", "--timeout", "40", "--kill", "a1@0.8+1",
                                   "--settle", "0.3", "--workdir", str(work), "--quiet"),
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-4000:]
    live = json.loads(r.stdout)
    assert live["formation_reached"] and [k["agent"] for k in live["kills"]] == ["a1"]
    text = (work / "a1.toml").read_text()
    assert 'vehicle_link = "udp/127.0.0.1:' in text and "state_file" not in text
    assert live["emulators"]["a1"]["failsafes"] == 1, live["emulators"]  # it braked while no daemon flew it
    host = json.loads((work / "vehicles.log").read_text().strip().splitlines()[-1])
    vehicle = host["vehicles"]["a1"]
    assert vehicle["counters"]["driver_changes"] == 1 and vehicle["truth"]["errors"] == 0
    assert host["vehicles"]["a2"]["counters"]["driver_changes"] == 0
    assert "vehicle a1: a new driver session" in (work / "vehicles.log").read_text()
    assert live["vehicle_host_cpu_percent"] is not None


def test_a_launch_has_its_vehicles_send_their_state_five_times_a_tick_within_50_to_200_hz():
    """A daemon reads its vehicle's newest state once per tick; every datagram beyond a few
    per tick is work for the vehicle host and the daemon's link thread (12 daemons of
    reshape-12-moving at T = 0.1 s missed 330 deadlines with 200 Hz, 1 with 50 Hz)."""
    from agentd.tools.launch import vehicle_state_rate_hz

    assert [vehicle_state_rate_hz(T) for T in (0.01, 0.02, 0.05, 0.1, 0.5)] == [200.0, 200.0, 100.0, 50.0, 50.0]
    assert all(T * vehicle_state_rate_hz(T) >= 2.0 for T in (0.01, 0.015, 0.02, 0.05, 0.1))  # at least two per tick


def test_a_launch_hands_out_ports_below_the_ephemeral_range():
    """The vehicle host binds the UDP ports its launch picked while the daemons' drivers open
    sockets of their own (on ports the kernel picks from its ephemeral range): ports picked
    there and released were once taken by such a socket first ("cannot bind ... Address
    already in use"). free_udp_ports and free_port pick below that range, distinct, bindable."""
    import socket

    from agentd.tools.launch import _ephemeral_low, free_port, free_udp_ports

    low = _ephemeral_low()
    ports = free_udp_ports(40)
    assert len(set(ports)) == 40 and all(1024 <= p < low for p in ports), (low, ports)
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in ports]
    try:
        for s, p in zip(socks, ports):
            s.bind(("127.0.0.1", p))
    finally:
        for s in socks:
            s.close()
    tcp = free_port()
    assert 1024 <= tcp < low
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", tcp))
