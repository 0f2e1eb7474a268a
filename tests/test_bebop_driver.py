"""The Bebop driver (drivers/bebop.py) over real sockets on 127.0.0.1: against the Bebop
emulator (sim/emulators/bebop.py) for start-up, velocity tracking with a rotated heading, command
timeout, landing, health and the PCMD period; against a tiny fake drone written here for
the link details (acks of repeats, pongs, retries, garbage)."""

from __future__ import annotations

import json
import math
import socket
import statistics
import threading
import time

import numpy as np
import pytest

from drivers.bebop import BebopDriverSettings
from drivers import bebop_proto as bp
from drivers.base import DriverError, driver_class
from drivers.bebop import BebopDriver, velocity_to_pcmd
from fleetlib import wait_for
from hoststall import StallMeter

pytestmark = pytest.mark.timeout(60)

emu_mod = pytest.importorskip("sim.emulators.bebop")
BebopEmulator, BebopEmulatorSettings = emu_mod.BebopEmulator, emu_mod.BebopEmulatorSettings


def settings(port: int, **kw) -> BebopDriverSettings:
    base = dict(host="127.0.0.1", discovery_port=port, d2c_port=0, connect_timeout_s=5.0)
    base.update(kw)
    return BebopDriverSettings(**base)


class Rig:
    """An emulator and a driver wired together (pose_callback -> set_pose); closes both."""

    def __init__(self, *, start=(1.0, 2.0, 0.0), yaw=0.0, mission_z=1.0, drv=None, **emu):
        self.mocap = True
        self.drv: BebopDriver | None = None
        self.emu = BebopEmulator(BebopEmulatorSettings(host="127.0.0.1", discovery_port=0, start_enu_m=start,
                                                       start_yaw_enu_rad=yaw, **emu), pose_callback=self._pose)
        self.emu.start()
        self.drv = BebopDriver(settings(self.emu.discovery_port, **(drv or {})), (start[0], start[1], mission_z))

    def _pose(self, p, yaw, stamp):
        if self.mocap and self.drv is not None:
            self.drv.set_pose(p, yaw, stamp)

    def close(self):
        if self.drv is not None:
            self.drv.close()
        self.emu.close()


@pytest.fixture
def rig_factory():
    rigs = []

    def make(**kw):
        r = Rig(**kw)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


def track(rig: Rig, v_cmd, duration_s: float) -> np.ndarray:
    """Command v_cmd at 20 Hz for duration_s; the emulator's true velocity at the end."""
    t_end = time.monotonic() + duration_s
    while time.monotonic() < t_end:
        rig.drv.send_velocity(np.asarray(v_cmd, float))
        time.sleep(0.05)
    return np.array(rig.emu.snapshot()["velocity_enu_m_s"])


# ------------------------------------------------------------------ pure conventions
def test_pcmd_conventions_match_protocols_md():
    s = BebopDriverSettings(max_tilt_deg=10.0, max_vertical_speed_m_s=0.7, max_rotation_speed_deg_s=60.0)
    a = 9.81 * math.tan(math.radians(5.0))  # half of max tilt
    # facing east: east acceleration = forward = pitch +
    roll, pitch, yaw, gaz = velocity_to_pcmd((a, 0.0), 0.35, 0.0, 0.0, s)
    assert abs(pitch - 50) < 1e-6 and abs(roll) < 1e-6 and abs(gaz - 50) < 1e-6 and yaw == 0
    # facing east: north acceleration = to the left = roll -
    roll, pitch, *_ = velocity_to_pcmd((0.0, a), 0.0, 0.0, 0.0, s)
    assert abs(roll + 50) < 1e-6 and abs(pitch) < 1e-6
    # facing north: east acceleration = to the right = roll +
    roll, pitch, *_ = velocity_to_pcmd((a, 0.0), 0.0, 0.0, math.pi / 2, s)
    assert abs(roll - 50) < 1e-6 and abs(pitch) < 1e-6
    # ENU yaw rate + (counter-clockwise) = Bebop yaw - ; clamped to 100 %
    *_, yaw, _ = velocity_to_pcmd((0.0, 0.0), 0.0, math.radians(30.0), 0.0, s)
    assert abs(yaw + 50) < 1e-6
    assert velocity_to_pcmd((100.0, 0.0), 5.0, -5.0, 0.0, s)[1:] == (100.0, 100.0, 100.0)


def test_registered():
    assert driver_class("bebop") is BebopDriver


def test_set_pose_drops_bad_poses():
    d = BebopDriver(BebopDriverSettings(), (0.0, 0.0, 1.0))
    d.set_pose((1.0, 2.0, 3.0), 0.5, time.time())
    d.set_pose((float("nan"), 0, 0), 0.0, time.time())
    d.set_pose((1.0, 2.0), 0.0, time.time())
    d.set_pose((1.0, 2.0, 3.0), 0.5, 1.0)  # older than the last
    assert d.counters["bad_mocap"] == 3 and d.counters["mocap"] == 1
    st = d.state()
    assert np.allclose(st.position_m, (1, 2, 3)) and not st.healthy  # no drone yet
    d.close()
    d.close()


# ------------------------------------------------------------------ against the emulator
@pytest.mark.parametrize("plant", ["tilt", "dynamic"])
def test_start_hovers_at_the_mission_altitude_and_tracks_east_and_north(rig_factory, plant):
    """Against both emulator plants: the simple tilt model and the 12-state quadrotor."""
    r = rig_factory(start=(1.0, 2.0, 0.0), yaw=0.7, mission_z=1.4, plant=plant)
    t0 = time.monotonic()
    r.drv.start()
    print(f"\nstart took {time.monotonic() - t0:.2f} s")
    snap = r.emu.snapshot()
    assert snap["flying_state"] in ("hovering", "flying")
    assert abs(snap["position_enu_m"][2] - 1.4) < 0.1, snap["position_enu_m"]
    assert abs(snap["max_tilt_deg"] - 10.0) < 1e-6
    st = r.drv.state()
    assert st.healthy and st.flying, st.detail
    assert abs(st.position_m[2] - 1.4) < 0.1
    for v_cmd in ((0.5, 0.0, 0.0), (0.0, 0.5, 0.0)):
        for _ in range(100):  # the daemon holds every tick
            if np.linalg.norm(track(r, (0.0, 0.0, 0.0), 0.05)) < 0.02:
                break
        else:
            raise AssertionError(f"not at rest: {r.emu.snapshot()['velocity_enu_m_s']}")
        # the loop's response is two lags, about 0.1 s and response_tau_s (0.5 s): 93 % at 1.5 s
        v = track(r, v_cmd, 1.5)
        err = np.linalg.norm(v - v_cmd) / 0.5
        print(f"command {v_cmd}: true velocity after 1.5 s {np.round(v, 3)}, error {100 * err:.1f} % of 0.5 m/s")
        assert err < 0.10, (v_cmd, v)
        est = r.drv.state().velocity_m_s
        assert np.linalg.norm(est - v) < 0.1, (est, v)
    r.drv.hold()
    assert r.drv.counters["garbage"] == 0 and r.drv.counters["pongs"] >= 1


def test_velocity_follows_a_step_as_the_lag_it_is_set_to_and_holds_whatever_the_drag(rig_factory):
    """The velocity loop makes the drone's velocity follow a command as two lags in cascade
    (its attitude's, about 0.1 s, and ``response_tau_s``) with unity gain, on a drone with
    twice the emulator's default drag (1.0 1/s; the feed-forward starts at 0.3): the
    controller's lag model (agentd/control/lag.py) can fit that. The loop before gave
    (1.5 + 0.3) / (1.5 + drag) of the command at first (here 72 %) and a slow integral
    crept up the rest, overshooting on the emulator's default drag by 5 % for seconds
    (docs/results/moving.md). And the measured position is the drone's now, not the newest
    mocap pose's (20 Hz here: up to 50 ms, 20 mm at 0.4 m/s, behind)."""
    r = rig_factory(start=(0.0, 0.0, 0.0), mission_z=1.0, drag_1_s=1.0)
    r.drv.start()
    track(r, (0.0, 0.0, 0.0), 0.5)
    tau = BebopDriverSettings().response_tau_s if hasattr(BebopDriverSettings, "response_tau_s") else 0.5
    t0 = time.monotonic()
    rows, pos_err = [], []
    while time.monotonic() - t0 < 4.0:
        r.drv.send_velocity(np.array([0.3, 0.0, 0.0]))
        st = r.drv.state()
        snap = r.emu.snapshot()
        rows.append((time.monotonic() - t0, snap["velocity_enu_m_s"][0]))
        if time.monotonic() - t0 > 1.0:
            pos_err.append(float(np.linalg.norm(np.asarray(st.position_m[:2]) - np.asarray(snap["position_enu_m"][:2]))))
        time.sleep(0.02)
    t, v = np.array(rows).T
    t63 = float(t[np.argmax(v >= 0.632 * 0.3)])
    late = v[t > 3.0]
    print(f"\nstep 0.3 m/s, drag 1.0 1/s: t63 {t63:.2f} s (set {tau:g} + about 0.1), peak {v.max():.3f}, "
          f"after 3 s {late.min():.3f}-{late.max():.3f} m/s, learned drag {getattr(r.drv, 'drag_1_s', math.nan):.2f} 1/s; "
          f"position from mocap p95 {np.percentile(pos_err, 95) * 1e3:.1f} mm from the truth")
    assert tau - 0.1 < t63 < tau + 0.35, t63
    assert v.max() < 0.3 * 1.03, v.max()  # no overshoot
    assert np.all(np.abs(late - 0.3) < 0.3 * 0.04), late  # unity gain
    assert np.percentile(pos_err, 95) < 0.006, np.percentile(pos_err, 95)
    # hold() (the daemon's hold, said once) keeps the loop on zero velocity until the next
    # command, past command_timeout_s: the drone stops and stays. Before, the command timed
    # out after 0.2 s, the driver sent zeros and the emulated drone glided on its drag.
    p_hold = np.array(r.emu.snapshot()["position_enu_m"])
    r.drv.hold()
    time.sleep(1.5)
    s1 = r.emu.snapshot()
    stop_m = float(np.linalg.norm(np.array(s1["position_enu_m"]) - p_hold))
    time.sleep(0.5)
    s2 = r.emu.snapshot()
    moved = float(np.linalg.norm(np.array(s2["position_enu_m"]) - np.array(s1["position_enu_m"])))
    print(f"held: stopped from 0.3 m/s in {stop_m:.3f} m, {np.linalg.norm(s1['velocity_enu_m_s']):.3f} m/s "
          f"1.5 s on, then {moved * 1e3:.1f} mm in 0.5 s")
    assert stop_m < 0.12  # braking at the bound, 1 m/s^2: 0.05 m and the attitude's lag; a glide: 0.3 m
    assert np.linalg.norm(s1["velocity_enu_m_s"]) < 0.03
    assert moved < 0.015  # creeping to rest


def test_command_timeout_sends_zeros_and_land_lands(rig_factory):
    r = rig_factory(yaw=-2.0, mission_z=1.0)
    r.drv.start()
    track(r, (0.4, -0.2, 0.0), 0.5)
    t_last = time.time()
    time.sleep(0.2 + 0.3)
    log = r.emu.snapshot()["pcmd_log"]
    late = [e for e in log if e[0] > t_last + 0.2 + 0.05]
    assert late and all(e[1:] == (0, 0, 0, 0, 0) for e in late), late[:5]
    before = [e for e in log if t_last - 0.3 < e[0] < t_last]
    assert any(e[1] == 1 for e in before)  # it did fly the command before
    r.drv.land()
    wait_for(lambda: r.emu.snapshot()["flying_state"] == "landed", 10.0, "landed")
    wait_for(lambda: r.drv.flying_state == "landed", 2.0, "the driver sees landed")
    st = r.drv.state()
    assert not st.flying and st.healthy, st.detail  # landing was asked for
    log = r.emu.snapshot()["pcmd_log"]
    assert log[-1][1:] == (0, 0, 0, 0, 0)


def test_emergency_cuts_the_motors(rig_factory):
    r = rig_factory(mission_z=1.0)
    r.drv.start()
    r.drv.emergency()
    wait_for(lambda: r.emu.snapshot()["flying_state"] in ("emergency", "landed"), 3.0, "the motors cut")
    assert r.emu.snapshot()["position_enu_m"][2] == pytest.approx(0.0, abs=0.05)
    wait_for(lambda: not r.drv.state().flying, 3.0, "the driver sees it down")
    assert r.emu.snapshot()["pcmd_log"][-1][1:] == (0, 0, 0, 0, 0)


def test_pcmd_period(rig_factory):
    r = rig_factory()
    r.drv.start()
    with StallMeter() as host:  # the 2 s the last 80 PCMDs are sent in
        time.sleep(2.0)
    t = np.array([e[0] for e in r.emu.snapshot()["pcmd_log"][-80:]])
    d = np.diff(t) * 1000.0
    med, p99 = statistics.median(d), float(np.percentile(np.abs(d - 25.0), 99))
    print(f"\nPCMD period over {len(d)}: median {med:.2f} ms, p99 |period - 25 ms| {p99:.2f} ms, max {d.max():.2f} ms; {host}")
    # the stream keeps a 25 ms grid: the median period is on it (a stall moves one send and
    # the next catches up), and no period strays more than 5 ms plus what the host stalled
    # (a period is the difference of two arrival times: each can be late by a stall)
    assert abs(med - 25.0) < 1.0, d
    assert p99 <= 5.0 + 2 * host.max_s * 1e3, (p99, host)
    # ... and on average it is the rate: 79 periods in 79 x 25 ms (the two ends late by at
    # most a stall each), unless a stall longer than a period restarted the driver's schedule
    if host.max_s < 0.025:
        mean_ms = (t[-1] - t[0]) / (t.size - 1) * 1e3
        assert abs(mean_ms - 25.0) <= 0.5 + 2e3 * host.max_s / (t.size - 1), (mean_ms, host)


def test_emulator_gone_is_unhealthy_within_the_link_timeout(rig_factory):
    r = rig_factory()
    r.drv.start()
    assert r.drv.state().healthy
    r.mocap = False  # the emulator's callback must not feed poses after it closed
    r.emu.close()
    t0 = time.monotonic()
    p = r.drv.state().position_m
    while r.drv.state().healthy and time.monotonic() - t0 < 1.0 + 0.5:
        r.drv.set_pose(p, 0.0, time.time())  # mocap still fine: only the link is gone
        time.sleep(0.02)
    r.drv.set_pose(p, 0.0, time.time())
    st = r.drv.state()
    print(f"\nunhealthy {time.monotonic() - t0:.2f} s after the emulator closed: {st.detail}")
    assert not st.healthy and "nothing from the drone" in st.detail


def test_attach_reads_mocap_from_the_session():
    from agentd.bus.wire import MocapMsg, encode

    class Sample:
        def __init__(self, b):
            self.payload = type("P", (), {"to_bytes": lambda _self: b})()

    class Session:
        def declare_subscriber(self, key, cb):
            self.key, self.cb = key, cb
            return type("S", (), {"undeclare": lambda _self: None})()

    sess = Session()
    d = BebopDriver(BebopDriverSettings(), (0.0, 0.0, 1.0))
    d.attach(sess, "f1", "b2")
    assert sess.key == "dmpc/f1/mocap/b2"
    sess.cb(Sample(b"\xc1garbage"))
    sess.cb(Sample(encode(MocapMsg(sender="b3", seq=1, stamp_s=time.time(), position_m=np.zeros(3), yaw_rad=0.0))))
    sess.cb(Sample(encode(MocapMsg(sender="b2", seq=2, stamp_s=time.time(), position_m=np.array([1.0, 2.0, 3.0]), yaw_rad=0.4))))
    assert d.counters["bad_mocap"] == 2 and d.counters["mocap"] == 1
    st = d.state()
    assert np.allclose(st.position_m, (1, 2, 3)) and st.yaw_rad == pytest.approx(0.4)
    d.close()


def test_stale_mocap_is_unhealthy(rig_factory):
    r = rig_factory()
    r.drv.start()
    r.mocap = False
    wait_for(lambda: not r.drv.state().healthy, 0.3 + 0.5, "unhealthy")
    assert "motion-capture" in r.drv.state().detail
    r.mocap = True
    wait_for(lambda: r.drv.state().healthy, 1.0, "healthy again")


def test_handshake_busy_names_the_status():
    with BebopEmulator(BebopEmulatorSettings(host="127.0.0.1", discovery_port=0, handshake_status=-3999)) as emu:
        d = BebopDriver(settings(emu.discovery_port), (0.0, 0.0, 1.0))
        try:
            with pytest.raises(DriverError, match="busy"):
                d.start()
        finally:
            d.close()


def test_handshake_garbage_is_a_driver_error():
    with BebopEmulator(BebopEmulatorSettings(host="127.0.0.1", discovery_port=0, handshake_garbage=True)) as emu:
        d = BebopDriver(settings(emu.discovery_port), (0.0, 0.0, 1.0))
        try:
            t0 = time.monotonic()
            with pytest.raises(DriverError, match="not JSON"):
                d.start()
            assert time.monotonic() - t0 < 3.0
        finally:
            d.close()


def test_no_drone_is_a_driver_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    d = BebopDriver(settings(port), (0.0, 0.0, 1.0))
    try:
        with pytest.raises(DriverError, match="no handshake"):
            d.start()
    finally:
        d.close()


# ------------------------------------------------------------------ a tiny fake drone
class FakeDrone:
    """A handshake server and a UDP socket speaking the codec; records what arrives.
    ``ack`` False: never acks the controller's frames (to see the retries). ``nul``: the
    reply's trailing NUL "end" (with the JSON, as the firmware), "later" (in a send of its
    own 50 ms after) or "none" (firmware versions differ)."""

    def __init__(self, *, status=0, reply=None, ack=True, nul="end"):
        self.tcp = socket.socket()
        self.tcp.bind(("127.0.0.1", 0))
        self.tcp.listen(1)
        self.tcp.settimeout(0.1)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.udp.settimeout(0.1)
        self.port = self.tcp.getsockname()[1]
        self.status, self.reply, self.ack, self.nul = status, reply, ack, nul
        self.frames: list[tuple[float, bp.Frame]] = []
        self.dest = None
        self.seqs = bp.SeqCounters()
        self.stop = threading.Event()
        self.threads = [threading.Thread(target=f, daemon=True) for f in (self._tcp_loop, self._udp_loop)]
        for t in self.threads:
            t.start()

    def _tcp_loop(self):
        while not self.stop.is_set():
            try:
                conn, addr = self.tcp.accept()
            except socket.timeout:
                continue
            with conn:
                req = json.loads(conn.recv(4096))
                self.dest = (addr[0], req["d2c_port"])
                if self.reply is not None:
                    conn.sendall(self.reply)
                    continue
                conn.sendall(bp.handshake_reply(self.udp.getsockname()[1], self.status, nul=self.nul == "end"))
                if self.nul == "later":
                    time.sleep(0.05)
                    try:
                        conn.sendall(b"\0")
                    except OSError:  # the controller may have closed on the complete JSON already
                        pass

    def _udp_loop(self):
        while not self.stop.is_set():
            try:
                data, _ = self.udp.recvfrom(65535)
            except (socket.timeout, OSError):
                continue
            frames, _ = bp.unpack_datagram(data)
            for f in frames:
                self.frames.append((time.monotonic(), f))
                if f.type == bp.DATA_WITH_ACK and self.ack:
                    self.send(bp.pack_frame(bp.ack_for(f)))

    def send(self, data: bytes):
        self.udp.sendto(data, self.dest)

    def event(self, name, *args, seq=0):
        return bp.pack_frame(bp.Frame(bp.DATA_WITH_ACK, bp.BUF_D2C_EVENT, seq, bp.encode_command(name, *args)))

    def got(self, buffer=None, type_=None):
        return [f for _, f in list(self.frames) if (buffer is None or f.buffer == buffer) and (type_ is None or f.type == type_)]

    def close(self):
        self.stop.set()
        for t in self.threads:
            t.join(1.0)
        self.tcp.close()
        self.udp.close()


def start_in_thread(d: BebopDriver):
    box = {}

    def run():
        try:
            d.start()
        except Exception as e:  # noqa: BLE001
            box["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, box


def test_fake_drone_refusal_and_bad_port():
    for status, word in ((-3998, "not ready"), (-3997, "wrong product"), (-4000, "error")):
        fake = FakeDrone(status=status)
        d = BebopDriver(settings(fake.port), (0.0, 0.0, 1.0))
        try:
            with pytest.raises(DriverError, match=word):
                d.start()
        finally:
            d.close()
            fake.close()
    fake = FakeDrone(reply=b'{"status": 0}')
    d = BebopDriver(settings(fake.port), (0.0, 0.0, 1.0))
    try:
        with pytest.raises(DriverError, match="c2d_port"):
            d.start()
    finally:
        d.close()
        fake.close()


@pytest.mark.parametrize("nul", ["end", "later", "none"])
def test_handshake_reply_with_or_without_its_trailing_nul(nul):
    """protocols.md: the reply's JSON may be followed by a NUL; the driver takes it either way."""
    fake = FakeDrone(nul=nul)
    d = BebopDriver(settings(fake.port, connect_timeout_s=2.0), (0.0, 0.0, 1.0))
    t, box = start_in_thread(d)
    try:
        wait_for(lambda: fake.got(bp.BUF_C2D_ACK), 3.0, "the first command after the handshake")
        assert d.handshake == {"status": 0, "c2d_port": fake.udp.getsockname()[1]}, box
        assert bp.decode_command(fake.got(bp.BUF_C2D_ACK)[0].payload)[0] == "PilotingSettings.MaxTilt"
    finally:
        d.close()
        fake.close()
    t.join(5.0)
    assert not t.is_alive()


def test_fake_drone_acks_repeats_pongs_and_survives_garbage():
    fake = FakeDrone()
    d = BebopDriver(settings(fake.port, connect_timeout_s=2.0), (0.0, 0.0, 1.0))
    d.set_pose((0, 0, 0), 0.0, time.time())
    t, box = start_in_thread(d)
    try:
        wait_for(lambda: len(fake.got(bp.BUF_C2D_ACK)) >= 5, 3.0, "the start-up commands")
        names = [bp.decode_command(f.payload)[0] for f in fake.got(bp.BUF_C2D_ACK)]
        assert names[:5] == ["PilotingSettings.MaxTilt", "SpeedSettings.MaxVerticalSpeed",
                             "SpeedSettings.MaxRotationSpeed", "Piloting.FlatTrim", "Common.AllStates"]
        assert bp.decode_command(fake.got(bp.BUF_C2D_ACK)[0].payload)[1]["current"] == pytest.approx(10.0)
        # garbage of every kind, then an event twice (a resend): acked twice, applied once
        for junk in (b"", b"\x02\x7f", b"\x02\x7f\x00\xff\xff\xff\xff", b"\x09\x7f\x00\x08\x00\x00\x00x",
                     bp.pack_frame(bp.Frame(bp.DATA, 127, 0, b"\x01\x09\x09\x00")),  # unknown command
                     bp.pack_frame(bp.Frame(bp.DATA, 127, 1, b"\x01\x04"))):  # truncated command
            fake.send(junk)
        fake.send(fake.event("PilotingState.FlyingStateChanged", 5, seq=7))
        fake.send(fake.event("PilotingState.FlyingStateChanged", 5, seq=7))
        ping = bp.pack_frame(bp.Frame(bp.DATA, bp.BUF_PING, 3, b"\x01\x00\x00\x00\x02\x00\x00\x00"))
        fake.send(ping)
        wait_for(lambda: len([f for f in fake.got(bp.ack_buffer(bp.BUF_D2C_EVENT), bp.ACK)]) >= 2, 2.0, "two acks")
        acks = fake.got(bp.ack_buffer(bp.BUF_D2C_EVENT), bp.ACK)
        assert [a.payload for a in acks] == [b"\x07", b"\x07"]
        wait_for(lambda: fake.got(bp.BUF_PONG), 2.0, "a pong")
        pong = fake.got(bp.BUF_PONG)[0]
        assert pong.payload == b"\x01\x00\x00\x00\x02\x00\x00\x00" and pong.type == bp.DATA
        assert d.counters["duplicates"] == 1 and d.counters["garbage"] >= 4
        assert d.counters["unknown_commands"] == 1 and d.counters["bad_commands"] == 1
        t.join(5.0)
        assert "emergency" in str(box.get("error")), box  # state 5: no take-off
        assert not d.state().healthy and "emergency" in d.state().detail
        assert not [f for f in fake.got(bp.BUF_C2D_ACK) if bp.decode_command(f.payload)[0] == "Piloting.TakeOff"]
    finally:
        d.close()
        fake.close()
    pcmds = [bp.decode_command(f.payload)[1] for f in fake.got(bp.BUF_C2D_NONACK)]
    assert pcmds and all(p["roll"] == p["pitch"] == p["yaw"] == p["gaz"] == 0 for p in pcmds)  # nothing unasked


def test_fake_drone_without_acks_gets_five_retries_then_an_error():
    fake = FakeDrone(ack=False)
    d = BebopDriver(settings(fake.port), (0.0, 0.0, 1.0))
    try:
        with StallMeter() as host:
            t0 = time.monotonic()
            with pytest.raises(DriverError, match="no ACK for PilotingSettings.MaxTilt"):
                d.start()
            took = time.monotonic() - t0
        frames = fake.got(bp.BUF_C2D_ACK)
        assert len(frames) == 6 and len({f.seq for f in frames}) == 1  # the same frame, resent
        stamps = [t for t, f in fake.frames if f.buffer == bp.BUF_C2D_ACK]
        gaps = np.diff(stamps)
        # resent every 0.15 s: a gap is the difference of two arrival times, each late by
        # at most a stall of the host; the six waits are each late by at most one
        stall = host.max_s
        assert np.all(gaps > 0.13 - stall) and np.all(gaps < 0.25 + 2 * stall), (gaps, host)
        assert 0.8 < took < 1.5 + 6 * stall, (took, host)
    finally:
        d.close()
        fake.close()


def test_a_hostile_handshake_reply_is_a_driver_error():
    """Found by fuzzing: a reply nested 5000 levels deep used to raise RecursionError out
    of start()."""
    fake = FakeDrone(reply=b"[" * 5000)
    d = BebopDriver(settings(fake.port), (0.0, 0.0, 1.0))
    try:
        with pytest.raises(DriverError):
            d.start()
    finally:
        d.close()
        fake.close()
