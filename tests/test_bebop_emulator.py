"""The Bebop 2 emulator (:mod:`sim.emulators.bebop`) over real TCP/UDP sockets on 127.0.0.1.

The controller here is written from :mod:`drivers.bebop_proto` only (no driver): TCP
handshake, then a UDP socket with a receive thread that keeps pings, navdata, events and
acks. Every wait polls against a deadline; every emulator, socket and process is closed
in a finally block.
"""

from __future__ import annotations

import json
import math
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers import bebop_proto as bp
from sim.emulators.bebop import BebopEmulator, BebopEmulatorSettings, InvalidEmulatorSettings, ZenohMocap

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.timeout(60)


def wait_for(cond, timeout_s: float, what: str, period_s: float = 0.02):
    deadline = time.monotonic() + timeout_s
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(period_s)


def handshake(port: int, d2c_port: int, *, nul: bool = False) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=3.0) as c:
        c.sendall(bp.handshake_request(d2c_port) + (b"\0" if nul else b""))
        data = b""
        while True:
            chunk = c.recv(4096)
            if not chunk:
                return data
            data += chunk


class Controller:
    """A minimal ARSDK3 controller: d2c UDP socket, handshake, rx thread."""

    def __init__(self, emu: BebopEmulator, *, auto_ack: bool = True, auto_pong: bool = True):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.auto_ack, self.auto_pong = auto_ack, auto_pong
        self.lock = threading.Lock()
        self.pings: list[bp.Frame] = []
        self.events: list[tuple[float, bp.Frame, str, dict]] = []
        self.acks: list[bp.Frame] = []
        self.nav: dict[str, dict] = {}
        self.nav_count = 0
        self.seq = bp.SeqCounters()
        self.stop = threading.Event()
        reply = bp.parse_handshake_reply(handshake(emu.discovery_port, self.sock.getsockname()[1]))
        self.c2d = ("127.0.0.1", reply["c2d_port"])
        self.thread = threading.Thread(target=self._rx, daemon=True)
        self.thread.start()

    def _rx(self) -> None:
        while not self.stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65535)
            except (socket.timeout, OSError):
                continue
            frames, errors = bp.unpack_datagram(data)
            assert not errors, errors
            for f in frames:
                with self.lock:
                    if f.type == bp.ACK:
                        self.acks.append(f)
                    elif f.buffer == bp.BUF_PING:
                        self.pings.append(f)
                        if self.auto_pong:
                            self.send(bp.DATA, bp.BUF_PONG, f.payload)
                    elif f.buffer == bp.BUF_D2C_NAV:
                        name, args = bp.decode_command(f.payload)
                        self.nav[name] = args
                        self.nav_count += 1
                    elif f.buffer == bp.BUF_D2C_EVENT:
                        name, args = bp.decode_command(f.payload)
                        self.events.append((time.monotonic(), f, name, args))
                        if self.auto_ack:
                            self.ack(f)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.c2d)

    def send(self, ftype: int, buffer: int, payload: bytes, seq: int | None = None) -> int:
        seq = self.seq.next(buffer) if seq is None else seq
        self.send_raw(bp.pack_frame(bp.Frame(ftype, buffer, seq, payload)))
        return seq

    def ack(self, f: bp.Frame) -> None:
        self.send_raw(bp.pack_frame(bp.ack_for(f, self.seq)))

    def command(self, name: str, *args, buffer: int = bp.BUF_C2D_ACK, seq: int | None = None) -> int:
        return self.send(bp.DATA_WITH_ACK, buffer, bp.encode_command(name, *args), seq)

    def pcmd(self, roll=0, pitch=0, yaw=0, gaz=0) -> None:
        self.send(bp.DATA, bp.BUF_C2D_NONACK, bp.pcmd(roll, pitch, yaw, gaz, self.seq.next(200)))

    def acks_for(self, buffer: int, seq: int) -> int:
        with self.lock:
            return sum(1 for a in self.acks if a.buffer == buffer + 128 and a.payload == bytes([seq]))

    def event_names(self) -> list[str]:
        with self.lock:
            return [e[2] for e in self.events]

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=1.0)
        self.sock.close()


def fly(ctl: Controller, duration_s: float, **pct) -> None:
    """Stream one PCMD at 40 Hz for ``duration_s``."""
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        ctl.pcmd(**pct)
        time.sleep(0.025)


def emulator(**kw) -> BebopEmulator:
    kw.setdefault("discovery_port", 0)
    return BebopEmulator(BebopEmulatorSettings(**kw)).__enter__()


def test_settings_are_validated():
    for bad in (dict(discovery_port=70000), dict(start_enu_m=(0, 0)), dict(navdata_rate_hz=0),
                dict(battery_percent=101), dict(tilt_tau_s=-1), dict(handshake_garbage=1)):
        with pytest.raises(InvalidEmulatorSettings):
            BebopEmulatorSettings(**bad)


def test_handshake_good_busy_and_garbage():
    good, busy, garbage = emulator(), emulator(handshake_status=-3999), emulator(handshake_garbage=True)
    try:
        for emu, nul in ((good, False), (good, True)):
            reply = bp.parse_handshake_reply(handshake(emu.discovery_port, 40000, nul=nul))
            assert reply["c2d_port"] == emu.c2d_port > 0
        assert good.snapshot()["counters"]["handshakes"] == 2 and good.snapshot()["connected"]
        with pytest.raises(bp.ProtoError, match="busy"):
            bp.parse_handshake_reply(handshake(busy.discovery_port, 40000))
        with pytest.raises(bp.ProtoError, match="not JSON"):
            bp.parse_handshake_reply(handshake(garbage.discovery_port, 40000))
        for emu in (busy, garbage):
            snap = emu.snapshot()
            assert not snap["connected"] and snap["counters"]["handshakes_refused"] == 1
        # a request without a d2c_port is refused with status -4000 (error)
        with socket.create_connection(("127.0.0.1", good.discovery_port), timeout=3.0) as c:
            c.sendall(b'{"controller_type": "x"}')
            with pytest.raises(bp.ProtoError, match="error"):
                bp.parse_handshake_reply(c.recv(4096))
    finally:
        for emu in (good, busy, garbage):
            emu.close()


def test_pings_pongs_and_events_resent_until_acked():
    emu = emulator(ping_period_s=0.1)
    ctl = None
    try:
        ctl = Controller(emu, auto_ack=False)
        wait_for(lambda: len(ctl.pings) >= 3, 3.0, "pings")
        assert all(len(p.payload) == 8 and p.type == bp.DATA for p in ctl.pings)
        sec, nsec = np.frombuffer(ctl.pings[-1].payload, "<u4")
        assert abs(int(sec) - time.time()) < 5 and nsec < 1_000_000_000
        wait_for(lambda: emu.snapshot()["counters"]["pongs"] >= 2, 2.0, "pongs accepted")
        # AllStates without acking: the first event is resent (same seq), at most 5 times
        seq = ctl.command("Common.AllStates")
        wait_for(lambda: ctl.acks_for(bp.BUF_C2D_ACK, seq), 2.0, "the ack of AllStates")
        wait_for(lambda: len(ctl.events) >= 4, 2.0, "resent events")
        with ctl.lock:
            first = ctl.events[0]
            repeats = [e for e in ctl.events if e[1].seq == first[1].seq and e[2] == first[2]]
        assert len(repeats) >= 3 and all(e[1].type == bp.DATA_WITH_ACK for e in repeats)
        gaps = np.diff([e[0] for e in repeats])
        assert gaps.min() > 0.1, gaps  # 150 ms ack timeout
        # acking from now on: the rest arrive once each, the pending one stops repeating
        with ctl.lock:
            ctl.auto_ack = True
            ctl.ack(ctl.events[-1][1])
        wait_for(lambda: "CommonState.AllStatesChanged" in ctl.event_names(), 8.0, "AllStatesChanged")
        time.sleep(0.5)
        names = ctl.event_names()
        assert {"PilotingSettingsState.MaxTiltChanged", "SpeedSettingsState.MaxVerticalSpeedChanged",
                "SpeedSettingsState.MaxRotationSpeedChanged", "CommonState.BatteryStateChanged",
                "PilotingState.FlyingStateChanged"} <= set(names)
        after_first = [n for n in names if n != names[0]]
        assert len(after_first) == len(set(after_first)), names  # acked events are not resent
        with ctl.lock:
            battery = [e[3] for e in ctl.events if e[2] == "CommonState.BatteryStateChanged"]
        assert battery[0] == {"percent": 87}
        assert emu.snapshot()["pending_events"] == 0
    finally:
        if ctl:
            ctl.close()
        emu.close()


def test_repeated_frame_is_acked_twice_applied_once():
    emu = emulator()
    ctl = None
    try:
        ctl = Controller(emu)
        before = emu.snapshot()["counters"]["commands"]
        for _ in range(2):
            ctl.command("PilotingSettings.MaxTilt", 12.0, seq=42)
        wait_for(lambda: ctl.acks_for(bp.BUF_C2D_ACK, 42) >= 2, 2.0, "two acks")
        wait_for(lambda: "PilotingSettingsState.MaxTiltChanged" in ctl.event_names(), 2.0, "MaxTiltChanged")
        time.sleep(0.2)
        snap = emu.snapshot()
        assert snap["counters"]["commands"] == before + 1 and snap["counters"]["duplicates"] == 1
        assert snap["max_tilt_deg"] == 12.0
        assert ctl.event_names().count("PilotingSettingsState.MaxTiltChanged") == 1
        with ctl.lock:
            tilt = [e[3] for e in ctl.events if e[2] == "PilotingSettingsState.MaxTiltChanged"][0]
        assert tilt["current"] == pytest.approx(12.0) and (tilt["min"], tilt["max"]) == (5.0, 35.0)
        # out of range: clamped; a new seq is applied
        ctl.command("SpeedSettings.MaxVerticalSpeed", 9.0)
        ctl.command("SpeedSettings.MaxRotationSpeed", 1.0, seq=43)
        wait_for(lambda: emu.snapshot()["max_rotation_speed_deg_s"] == 10.0, 2.0, "rotation clamped")
        assert emu.snapshot()["max_vertical_speed_m_s"] == 2.5
        # an unknown command is acked and counted
        seq = ctl.send(bp.DATA_WITH_ACK, bp.BUF_C2D_ACK, b"\x01\x63\x09\x00")
        wait_for(lambda: ctl.acks_for(bp.BUF_C2D_ACK, seq), 2.0, "ack of an unknown command")
        assert emu.snapshot()["counters"]["unknown_commands"] == 1
    finally:
        if ctl:
            ctl.close()
        emu.close()


def test_flight_takeoff_pcmd_axes_and_landing():
    emu = emulator(start_enu_m=(1.0, 2.0, 0.0), drag_1_s=1.5)  # more drag than the default: settles sooner
    ctl = None
    try:
        ctl = Controller(emu)
        ctl.command("PilotingSettings.MaxTilt", 20.0)
        ctl.command("SpeedSettings.MaxVerticalSpeed", 1.0)
        ctl.command("SpeedSettings.MaxRotationSpeed", 90.0)
        ctl.command("Piloting.FlatTrim")
        wait_for(lambda: emu.snapshot()["max_rotation_speed_deg_s"] == 90.0, 2.0, "settings")
        assert emu.snapshot()["flying_state"] == "landed"
        ctl.command("Piloting.TakeOff")
        wait_for(lambda: emu.snapshot()["flying_state"] == "takingoff", 1.0, "takingoff")
        wait_for(lambda: emu.snapshot()["flying_state"] == "hovering", 4.0, "hovering")
        p0 = np.array(emu.snapshot()["position_enu_m"])
        assert p0 == pytest.approx([1.0, 2.0, 1.0], abs=0.02)
        wait_for(lambda: ctl.nav.get("PilotingState.AltitudeChanged", {}).get("altitude", 0) > 0.95, 1.0, "altitude")
        assert ctl.nav["PilotingState.PositionChanged"] == {"latitude": 500.0, "longitude": 500.0, "altitude": 500.0}
        wait_for(lambda: [bp.FLYING_STATES[e[3]["state"]] for e in list(ctl.events)
                          if e[2] == "PilotingState.FlyingStateChanged"] == ["takingoff", "hovering"], 1.0,
                 "takingoff, hovering events")

        # pitch +50: forward along the heading (yaw 0 ENU = east: +x)
        fly(ctl, 1.0, pitch=50)
        s = emu.snapshot()
        d = np.array(s["position_enu_m"]) - p0
        assert d[0] > 0.3 and abs(d[1]) < 0.05 and abs(d[2]) < 0.05, d
        assert s["flying_state"] == "flying" and s["pitch_rad"] < 0  # nose down, aeronautical pitch
        # SpeedChanged is NED: east is speedY (the newest navdata is up to one period old)
        wait_for(lambda: abs(ctl.nav["PilotingState.SpeedChanged"]["speedY"]
                             - emu.snapshot()["velocity_enu_m_s"][0]) < 0.12, 1.0, "SpeedChanged agreeing")
        speed = ctl.nav["PilotingState.SpeedChanged"]
        assert speed["speedY"] > 0.3 and abs(speed["speedX"]) < 0.05 and abs(speed["speedZ"]) < 0.05
        assert s["last_pcmd"]["pitch"] == 50 and s["last_pcmd"]["flag"] == 1
        # no watchdog: without PCMDs it keeps the last one and keeps accelerating forward
        v1 = s["velocity_enu_m_s"][0]
        time.sleep(0.3)
        assert emu.snapshot()["velocity_enu_m_s"][0] > v1
        # zeros (flag 0, roll and pitch not to be used) are a real Bebop's own hover, which
        # holds its place (bebop_autonomy: a zero command hovers); until the emulator did so
        # it glided on its drag (here 1.5 1/s: a fifth of its speed after 1 s; at the default
        # 0.5 1/s, 0.6 m/s glided 1.2 m, into posts and out of rooms)
        v0 = float(np.linalg.norm(emu.snapshot()["velocity_enu_m_s"]))
        fly(ctl, 1.0)
        s = emu.snapshot()
        print(f"\nfrom {v0:.2f} m/s: {np.linalg.norm(s['velocity_enu_m_s']):.3f} m/s after 1 s of zeros")
        assert np.linalg.norm(s["velocity_enu_m_s"]) < 0.1 * v0 and s["last_pcmd"]["flag"] == 0
        fly(ctl, 1.0)

        # roll +50: right, i.e. -y when heading east
        p1 = np.array(s["position_enu_m"])
        fly(ctl, 1.0, roll=50)
        d = np.array(emu.snapshot()["position_enu_m"]) - p1
        assert d[1] < -0.3 and abs(d[0]) < 0.15, d
        wait_for(lambda: ctl.nav["PilotingState.SpeedChanged"]["speedX"] < -0.3, 0.5, "speed south in NED")
        fly(ctl, 2.0)

        # gaz +50 raises z
        z0 = emu.snapshot()["position_enu_m"][2]
        fly(ctl, 1.0, gaz=50)
        s = emu.snapshot()
        assert s["position_enu_m"][2] - z0 > 0.3
        assert ctl.nav["PilotingState.SpeedChanged"]["speedZ"] < -0.3  # NED: up is negative
        fly(ctl, 0.5)

        # yaw +50 turns clockwise: ENU yaw decreases, NED yaw increases (45 deg/s)
        yaw0 = emu.snapshot()["yaw_enu_rad"]
        fly(ctl, 1.0, yaw=50)
        s = emu.snapshot()
        turned = yaw0 - s["yaw_enu_rad"]
        assert math.radians(30) < turned < math.radians(65), math.degrees(turned)
        wait_for(lambda: ctl.nav["PilotingState.AttitudeChanged"]["yaw"] > math.radians(90 + 30), 0.5, "NED yaw")
        # now heading south-east: forward pitch moves along it
        fly(ctl, 0.3)
        p2 = np.array(emu.snapshot()["position_enu_m"])
        heading = emu.snapshot()["yaw_enu_rad"]
        fly(ctl, 1.0, pitch=50)
        d = np.array(emu.snapshot()["position_enu_m"]) - p2
        assert math.atan2(d[1], d[0]) == pytest.approx(heading, abs=0.15)
        fly(ctl, 0.2)

        ctl.command("Piloting.Landing")
        wait_for(lambda: emu.snapshot()["flying_state"] == "landing", 1.0, "landing")
        wait_for(lambda: emu.snapshot()["flying_state"] == "landed", 5.0, "landed")
        assert emu.snapshot()["position_enu_m"][2] == 0.0
        wait_for(lambda: [e[3]["state"] for e in ctl.events if e[2] == "PilotingState.FlyingStateChanged"][-2:]
                 == [bp.FLYING_STATES.index("landing"), bp.FLYING_STATES.index("landed")], 1.0, "landing, landed events")
        assert emu.snapshot()["counters"]["bad_datagrams"] == 0
    finally:
        if ctl:
            ctl.close()
        emu.close()


def test_emergency_and_link_loss_hover():
    emu = emulator(link_timeout_s=0.5, takeoff_altitude_m=0.5, ping_period_s=0.1, drag_1_s=2.0)
    ctl = None
    try:
        ctl = Controller(emu)  # its pongs keep the link up
        ctl.command("Piloting.TakeOff")
        wait_for(lambda: emu.snapshot()["flying_state"] == "hovering", 4.0, "hovering")
        ctl.pcmd(pitch=30)
        wait_for(lambda: emu.snapshot()["flying_state"] == "flying", 1.0, "flying")
        ctl.stop.set()  # controller goes silent (no pongs, no acks, no PCMD)
        wait_for(lambda: emu.snapshot()["link_lost"], 2.0, "link loss")
        wait_for(lambda: emu.snapshot()["flying_state"] == "hovering", 6.0, "hover after link loss")
        assert emu.snapshot()["counters"]["link_losses"] == 1
        ctl.command("Piloting.Emergency", buffer=bp.BUF_C2D_EMERGENCY)
        wait_for(lambda: emu.snapshot()["flying_state"] == "emergency", 1.0, "emergency")
        assert emu.snapshot()["position_enu_m"][2] == 0.0
        wait_for(lambda: emu.snapshot()["flying_state"] == "landed", 2.0, "landed after emergency")
    finally:
        if ctl:
            ctl.close()
        emu.close()


def test_garbage_is_counted_and_the_link_survives():
    emu = emulator(ping_period_s=0.1)
    ctl = None
    try:
        ctl = Controller(emu)
        rng = random.Random(1234)
        good = bp.pack_frame(bp.Frame(bp.DATA_WITH_ACK, 11, 7, bp.encode_command("Piloting.FlatTrim")))
        for i in range(3000):
            kind = i % 4
            if kind == 0:
                data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 64)))
            elif kind == 1:
                data = good[: rng.randrange(1, len(good))]  # truncated frame
            elif kind == 2:  # impossible sizes
                size = rng.choice([0, 3, 6, 1 << 20, 0xFFFFFFFF, len(good) + 5])
                data = bytes([bp.DATA, 10, 1]) + size.to_bytes(4, "little") + b"\x01\x00\x02\x00"
            else:  # a good header with a payload that is no command, or an unknown frame type
                data = bp.pack_frame(bp.Frame(bp.DATA, 10, 1, bytes(rng.randrange(256) for _ in range(3)))) \
                    if rng.random() < 0.5 else bytes([9, 10, 1, 8, 0, 0, 0, 0])
            ctl.send_raw(data)
            if i % 500 == 0:
                time.sleep(0.01)
        wait_for(lambda: emu.snapshot()["counters"]["datagrams"] >= 3000, 5.0, "every datagram handled")
        snap = emu.snapshot()["counters"]
        assert snap["bad_datagrams"] >= 2000 and snap["bad_commands"] + snap["unknown_commands"] > 0
        n = len(ctl.pings)
        wait_for(lambda: len(ctl.pings) >= n + 3, 2.0, "pings after the garbage")
        ctl.command("PilotingSettings.MaxTilt", 7.0)
        wait_for(lambda: emu.snapshot()["max_tilt_deg"] == 7.0, 2.0, "a good command after the garbage")
    finally:
        if ctl:
            ctl.close()
        emu.close()


def test_pose_callback_gets_the_true_pose_and_zenoh_mocap_encodes():
    poses = []
    emu = BebopEmulator(BebopEmulatorSettings(discovery_port=0, start_enu_m=(3.0, -1.0, 0.5), start_yaw_enu_rad=0.7,
                                              navdata_rate_hz=50.0),
                        pose_callback=lambda p, yaw, t: poses.append((p, yaw, t)))
    try:
        emu.start()
        wait_for(lambda: len(poses) >= 25, 2.0, "poses")  # runs before any controller connects
        p, yaw, t = poses[-1]
        assert list(p) == emu.snapshot()["position_enu_m"] == [3.0, -1.0, 0.5]
        assert yaw == pytest.approx(0.7) and abs(t - time.time()) < 1.0
        rate = (len(poses) - 1) / (poses[-1][2] - poses[0][2])
        assert 35 < rate < 65, rate
    finally:
        emu.close()

    from agentd.bus.wire import decode

    class Pub:
        def __init__(self):
            self.sent = []

        def put(self, payload):
            self.sent.append(payload)

        def undeclare(self):
            pass

    class Session:
        def __init__(self):
            self.keys, self.pub = [], Pub()

        def declare_publisher(self, key):
            self.keys.append(key)
            return self.pub

    session = Session()
    mocap = ZenohMocap(session, "lab", "b1")
    mocap(np.array([1.0, 2.0, 3.0]), 0.25, 100.0)
    mocap(np.array([1.5, 2.0, 3.0]), 0.5, 100.05)
    assert session.keys == ["dmpc/lab/mocap/b1"]
    msgs = [decode(b, "mocap", "b1") for b in session.pub.sent]
    assert [m.seq for m in msgs] == [1, 2] and list(msgs[1].position_m) == [1.5, 2.0, 3.0]
    assert msgs[0].yaw_rad == 0.25 and msgs[0].stamp_s == 100.0
    with pytest.raises(ValueError):
        ZenohMocap(session, "lab", "bad/id")


def test_cli_runs_with_ready_file_duration_and_rejects_bad_flags(tmp_path):
    ready = tmp_path / "bebop.ready"
    cmd = [sys.executable, "-m", "agentd.cli", "emulate", "bebop", "--port", "0", "--start", "1,2,0",
           "--yaw", "0.5", "--ready-file", str(ready), "--duration", "30"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        wait_for(lambda: ready.exists() or proc.poll() is not None, 20.0, "the ready file")
        assert proc.poll() is None, proc.communicate()
        info = json.loads(ready.read_text())
        assert info["pid"] == proc.pid and info["discovery_port"] > 0 and info["c2d_port"] > 0
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(3.0)
        reply = bp.parse_handshake_reply(handshake(info["discovery_port"], sock.getsockname()[1]))
        assert reply["c2d_port"] == info["c2d_port"]
        frames, errors = bp.unpack_datagram(sock.recvfrom(65535)[0])
        assert frames and not errors
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=5.0)
        assert proc.returncode == 0, err
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["emulator"] == "bebop" and summary["counters"]["handshakes"] == 1
        assert summary["position_enu_m"] == [1.0, 2.0, 0.0] and summary["duration_s"] < 30
    finally:
        sock.close()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()

    done = subprocess.run(cmd[:-2] + ["--duration", "0.5"], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert done.returncode == 0 and json.loads(done.stdout)["flying_state"] == "landed", done.stderr
    for bad_flags, word in ((["--start", "1,2"], "--start"), (["--start", "0,0,0", "--fleet", "f"], "--connect"),
                            (["--start", "0,0,0", "--takeoff-altitude", "-1"], "--takeoff-altitude")):
        bad = subprocess.run([sys.executable, "-m", "agentd.cli", "emulate", "bebop", "--port", "0", *bad_flags],
                             cwd=ROOT, capture_output=True, text=True, timeout=30)
        assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and word in bad.stderr, bad.stderr
        assert bad.stdout == ""


def test_cli_publishes_the_mocap_pose_over_zenoh(tmp_path):
    from agentd.bus.transport import open_session, tool_settings
    from agentd.bus.wire import decode

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    session = open_session(tool_settings((), (ep,)), what="test")
    got: list = []
    sub = session.declare_subscriber("dmpc/lab/mocap/b7", lambda sample: got.append(
        decode(bytes(sample.payload.to_bytes()), "mocap", "b7")))
    ready = tmp_path / "bebop.ready"
    proc = subprocess.Popen([sys.executable, "-m", "agentd.cli", "emulate", "bebop", "--port", "0", "--start", "4,5,0",
                             "--yaw", "1.0", "--fleet", "lab", "--id", "b7", "--connect", ep, "--ready-file", str(ready),
                             "--duration", "20"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: len(got) >= 5 or proc.poll() is not None, 20.0, "mocap poses")
        assert proc.poll() is None, proc.communicate()
        assert json.loads(ready.read_text())["mocap"] == "dmpc/lab/mocap/b7"
        m = got[-1]
        assert list(m.position_m) == [4.0, 5.0, 0.0] and m.yaw_rad == pytest.approx(1.0) and m.sender == "b7"
        assert [x.seq for x in got[:5]] == sorted(x.seq for x in got[:5])
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=5.0)
        assert proc.returncode == 0, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        sub.undeclare()
        session.close()


def test_a_hostile_handshake_request_is_refused_quietly():
    """Found by fuzzing: a request nested 5000 levels deep logged a traceback and got no
    reply; now it is refused like any request without a d2c_port."""
    emu = emulator()
    try:
        with socket.create_connection(("127.0.0.1", emu.discovery_port), timeout=3.0) as c:
            c.sendall(b"[" * 5000 + b"\0")
            with pytest.raises(bp.ProtoError, match="error"):
                bp.parse_handshake_reply(c.recv(4096))
    finally:
        emu.close()
