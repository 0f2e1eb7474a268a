"""Property-based fuzzing of every decoder and loader (the inputs and checks are in
``tests/fuzzlib.py``, shared with ``tests/fuzz_report.py``).

Each target's property: no input crashes the decoder or loader, and every rejection is
the module's documented error (``WireError``, ``MissionError``, ``MachineError``,
``ProtoError``, an error string of ``unpack_datagram``, a drop counted by the bus or the
MAVLink receivers) whose text says where the problem is: the field, the key, the file.

The examples per target are ``FUZZ_EXAMPLES`` (default 150), derandomized so that CI
runs the same inputs every time: ``FUZZ_EXAMPLES=5000 pytest tests/test_fuzz.py`` digs
deeper.
"""

from __future__ import annotations

import os
import socket
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fuzzlib as fz

settings.register_profile(
    "fuzz",
    max_examples=int(os.environ.get("FUZZ_EXAMPLES", "150")),
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)
FUZZ = settings.get_profile("fuzz")


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    yield fz.prepare_workdir(tmp_path_factory.mktemp("fuzz"))
    fz.close()


@pytest.mark.parametrize("target", fz.TARGETS, ids=lambda t: t.name)
def test_no_crash_and_every_rejection_says_where(target, workdir):
    @FUZZ
    @given(target.strategy)
    def run(case):
        target.check(case, workdir)

    run()


def test_the_targets_cover_every_message_type_and_loader():
    names = " ".join(t.name for t in fz.TARGETS)
    for what in ("wire", "bus", "mission", "machine", "bebop: datagrams", "bebop: command", "bebop: handshake",
                 "px4 emulator", "mavlink driver"):
        assert what in names
    seen = set()

    @settings(max_examples=300, derandomize=True, database=None, deadline=None)
    @given(fz.wire_messages)
    def collect(m):
        seen.add(m.TYPE)

    collect()
    assert seen == set(fz._WIRE_KINDS)


_docs = st.recursive(
    st.booleans() | st.integers() | st.floats() | st.text(max_size=6),
    lambda ch: st.lists(ch, max_size=3) | st.dictionaries(st.text(max_size=5), ch, max_size=3), max_leaves=10)


@FUZZ
@given(st.dictionaries(st.text(max_size=5), _docs, max_size=5))
def test_the_toml_writer_round_trips(doc):
    import tomllib

    assert fz._nan_equal(tomllib.loads(fz.toml_dumps(doc)), doc)


def test_the_checks_catch_what_they_should(workdir):
    """The properties are not vacuous: a vague error, an unnamed file, a crash are caught."""
    from agentd.config.mission import MissionError
    from agentd.bus.wire import WireError

    with pytest.raises(fz.Unclear):
        fz._check_wire_error(WireError("bad_field", "something is wrong"), b"", "state")
    path = workdir / "missions" / "fuzz.toml"
    data = b"[mission]\nname = 'x'\n"
    with pytest.raises(fz.Unclear):
        fz._check_loader_error(MissionError("elsewhere.toml", "mission.name", "bad"), path, data, fz._MISSION_LOCATIONS, ())
    with pytest.raises(fz.Unclear):
        fz._check_loader_error(MissionError(str(path), "", "bad"), path, data, fz._MISSION_LOCATIONS, ())
    with pytest.raises(fz.Unclear):
        fz._check_loader_error(MissionError(str(path), "sim.seed", "bad"), path, data, fz._MISSION_LOCATIONS,
                               ("controller.Hp",))
    fz._check_loader_error(MissionError(str(path), "controller.Hu", "must be <= Hp"), path, data, fz._MISSION_LOCATIONS,
                           ("controller.Hp",))
    assert fz.check_mission_file((b"\xff\xfe", ()), workdir) == "MissionError"
    assert fz.check_mission_file((fz.MISSION_FILE.read_bytes(), ()), workdir) is None


def _udp(port: int = 0) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.settimeout(0.2)
    return s


@pytest.mark.timeout(60)
def test_a_running_px4_emulator_survives_garbage():
    """Over real loopback UDP: 120 fuzzed datagrams to a running emulator; it counts every
    one, counts the garbage, and still answers a command afterwards."""
    from pymavlink.dialects.v20 import common as mav

    datagrams: list[bytes] = []

    @settings(max_examples=120, derandomize=True, database=None, deadline=None)
    @given(fz.mavlink_datagrams())
    def collect(d):
        if d:
            datagrams.append(d)

    collect()
    companion = _udp()
    emu = fz.PX4Emulator(fz.EmulatorSettings(port=companion.getsockname()[1]))
    try:
        emu.start()
        dest = ("127.0.0.1", emu.local_port)
        for d in datagrams:
            companion.sendto(d, dest)
        deadline = time.monotonic() + 10
        while emu.snapshot()["counters"]["datagrams"] < len(datagrams) and time.monotonic() < deadline:
            time.sleep(0.02)
        counters = emu.snapshot()["counters"]
        assert counters["datagrams"] == len(datagrams)
        assert counters["bad_frames"] + counters["unknown_messages"] > len(datagrams) // 3
        sender = mav.MAVLink(None, 191, 190)
        ask = sender.command_long_encode(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0)
        parser = mav.MAVLink(None)
        parser.robust_parsing = True
        acked = False
        deadline = time.monotonic() + 10
        while not acked and time.monotonic() < deadline:
            companion.sendto(ask.pack(sender), dest)
            end = time.monotonic() + 0.5
            while not acked and time.monotonic() < end:
                try:
                    data = companion.recv(65535)
                except socket.timeout:
                    continue
                for m in parser.parse_buffer(data) or []:
                    acked |= m.get_type() == "COMMAND_ACK" and m.command == mav.MAV_CMD_REQUEST_MESSAGE
        assert acked, "the emulator no longer answers after the garbage"
    finally:
        emu.close()
        companion.close()


def test_a_wire_error_must_name_the_mutated_key():
    from agentd.bus.wire import WireError

    e = WireError("bad_field", "seq: expected an int, found str", "seq")
    assert fz._names(e, "seq", "state") and not fz._names(e, "p", "state")
    e = WireError("bad_field", "offsets[cf1]: expected an array, found float", "offsets[cf1]")
    assert fz._names(e, "offs", "cmd") and not fz._names(e, "cmd", "cmd")
    assert fz._names(WireError("missing_field", "p, vel"), "vel", "state")
    assert fz._names(WireError("unknown_field", "pad"), "pad", "state")
    assert not fz._names(WireError("unknown_field", "pad"), "other", "state")
