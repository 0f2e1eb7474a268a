"""ARSDK3 codec: hand-computed bytes, round trips of every command, malformed input, fuzzing."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import bebop_proto as bp
from drivers.bebop_proto import (
    ACK,
    BUF_C2D_ACK,
    BUF_C2D_NONACK,
    BUF_D2C_EVENT,
    BUF_D2C_NAV,
    COMMANDS,
    DATA,
    DATA_WITH_ACK,
    FLYING_STATES,
    HEADER_SIZE,
    MAX_FRAME_SIZE,
    Dedup,
    Frame,
    ProtoError,
    SeqCounters,
    ack_buffer,
    ack_for,
    decode_command,
    encode_command,
    handshake_reply,
    handshake_request,
    pack_frame,
    parse_handshake_reply,
    pcmd,
    unpack_datagram,
)

# Representative values per wire type; floats exactly representable in float32.
_SAMPLES = {
    "u8": 200, "i8": -100, "u16": 65000, "i16": -30000, "u32": 4_000_000_000,
    "i32": -2_000_000_000, "float": -1.5, "double": 48.858370123456789, "enum": 3,
    "string": "bébop ✓",
}


# --- constants and ids ----------------------------------------------------------------------

def test_constants():
    assert (bp.ACK, bp.DATA, bp.DATA_LOW_LATENCY, bp.DATA_WITH_ACK) == (1, 2, 3, 4)
    assert (bp.BUF_PING, bp.BUF_PONG, bp.BUF_C2D_NONACK, bp.BUF_C2D_ACK, bp.BUF_C2D_EMERGENCY,
            bp.BUF_D2C_EVENT, bp.BUF_D2C_NAV) == (0, 1, 10, 11, 12, 126, 127)
    assert HEADER_SIZE == 7 and MAX_FRAME_SIZE <= 65507
    assert ack_buffer(126) == 254 and ack_buffer(11) == 139
    for bad in (-1, 128, 255):
        with pytest.raises(ValueError):
            ack_buffer(bad)


def test_command_ids_match_protocols_md():
    expected = {
        "Piloting.FlatTrim": (1, 0, 0), "Piloting.TakeOff": (1, 0, 1), "Piloting.PCMD": (1, 0, 2),
        "Piloting.Landing": (1, 0, 3), "Piloting.Emergency": (1, 0, 4),
        "PilotingSettings.MaxTilt": (1, 2, 1), "PilotingSettingsState.MaxTiltChanged": (1, 6, 1),
        "SpeedSettings.MaxVerticalSpeed": (1, 11, 0),
        "SpeedSettingsState.MaxVerticalSpeedChanged": (1, 12, 0),
        "SpeedSettings.MaxRotationSpeed": (1, 11, 1),
        "SpeedSettingsState.MaxRotationSpeedChanged": (1, 12, 1),
        "PilotingState.FlyingStateChanged": (1, 4, 1), "PilotingState.PositionChanged": (1, 4, 4),
        "PilotingState.SpeedChanged": (1, 4, 5), "PilotingState.AttitudeChanged": (1, 4, 6),
        "PilotingState.AltitudeChanged": (1, 4, 8), "Common.AllStates": (0, 4, 0),
        "CommonState.AllStatesChanged": (0, 5, 0), "CommonState.BatteryStateChanged": (0, 5, 1),
    }
    for name, ids in expected.items():
        assert COMMANDS[name][0] == ids, name
    assert len({ids for ids, _ in COMMANDS.values()}) == len(COMMANDS)  # no id shared
    assert [a for a, _ in COMMANDS["PilotingSettingsState.MaxTiltChanged"][1]] == ["current", "min", "max"]
    assert FLYING_STATES[5] == "emergency" and len(FLYING_STATES) == 9


# --- commands -------------------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_round_trips(name):
    spec = COMMANDS[name][1]
    args = [_SAMPLES[t] for _, t in spec]
    payload = encode_command(name, *args)
    got_name, got = decode_command(payload)
    assert got_name == name
    assert list(got) == [a for a, _ in spec]
    for (arg, typ), v in zip(spec, args):
        assert got[arg] == v, (arg, typ)
    (p, c, cmd) = COMMANDS[name][0]
    assert payload[:4] == bytes([p, c]) + struct.pack("<H", cmd)


def test_all_types_round_trip_through_a_synthetic_table(monkeypatch):
    spec = tuple((t, t) for t in _SAMPLES)
    monkeypatch.setitem(COMMANDS, "Test.All", ((9, 9, 300), spec))
    monkeypatch.setitem(bp._BY_ID, (9, 9, 300), "Test.All")
    args = [_SAMPLES[t] for t in _SAMPLES]
    payload = encode_command("Test.All", *args)
    assert payload[2:4] == b"\x2c\x01"  # 300 little-endian
    assert len(payload) == 4 + 1 + 1 + 2 + 2 + 4 + 4 + 4 + 8 + 4 + len(_SAMPLES["string"].encode()) + 1
    name, got = decode_command(payload)
    assert name == "Test.All" and list(got.values()) == args
    with pytest.raises(ProtoError, match="no NUL"):
        decode_command(payload[:-1])
    with pytest.raises(ValueError, match="'string'"):
        encode_command("Test.All", *args[:-1], "a\0b")
    with pytest.raises(ValueError, match="'string'"):
        encode_command("Test.All", *args[:-1], b"bytes")


def test_command_bytes_by_hand():
    assert encode_command("Common.AllStates") == b"\x00\x04\x00\x00"
    assert encode_command("Piloting.TakeOff") == b"\x01\x00\x01\x00"
    assert encode_command("PilotingState.FlyingStateChanged", 2) == b"\x01\x04\x01\x00\x02\x00\x00\x00"
    assert encode_command("PilotingSettings.MaxTilt", 10.0) == b"\x01\x02\x01\x00" + struct.pack("<f", 10.0)
    assert encode_command("CommonState.BatteryStateChanged", 87) == b"\x00\x05\x01\x00\x57"


@pytest.mark.parametrize("name,args,arg", [
    ("Piloting.PCMD", (1, 128, 0, 0, 0, 0), "roll"),
    ("Piloting.PCMD", (1, 0, -129, 0, 0, 0), "pitch"),
    ("Piloting.PCMD", (256, 0, 0, 0, 0, 0), "flag"),
    ("Piloting.PCMD", (1, 0, 0, 0, 0, -1), "timestampAndSeqNum"),
    ("Piloting.PCMD", (1, 0, 0, 1.5, 0, 0), "yaw"),
    ("Piloting.PCMD", (1, 0, 0, 0, True, 0), "gaz"),
    ("CommonState.BatteryStateChanged", (-1,), "percent"),
    ("PilotingState.FlyingStateChanged", (2**31,), "state"),
    ("PilotingSettings.MaxTilt", (1e39,), "current"),
    ("PilotingSettings.MaxTilt", ("10",), "current"),
])
def test_encode_rejects_out_of_range_naming_the_argument(name, args, arg):
    with pytest.raises(ValueError, match=f"'{arg}'"):
        encode_command(name, *args)


def test_encode_rejects_unknown_name_and_wrong_arity():
    with pytest.raises(ValueError, match="unknown command name"):
        encode_command("Piloting.Flip")
    with pytest.raises(ValueError, match="takes 1 arguments"):
        encode_command("PilotingSettings.MaxTilt")
    with pytest.raises(ValueError, match="takes 0 arguments"):
        encode_command("Piloting.TakeOff", 1)


def test_decode_command_errors():
    with pytest.raises(ProtoError, match=r"unknown command 1,9,9") as e:
        decode_command(b"\x01\x09\x09\x00")
    assert e.value.reason == "unknown command 1,9,9" and isinstance(e.value, ValueError)
    for short in (b"", b"\x01", b"\x01\x00\x01"):
        with pytest.raises(ProtoError, match="truncated command header"):
            decode_command(short)
    good = encode_command("PilotingState.PositionChanged", 48.0, 2.0, 500.0)
    for cut in range(4, len(good)):
        with pytest.raises(ProtoError, match="truncated argument"):
            decode_command(good[:cut])
    with pytest.raises(ProtoError, match="1 trailing bytes"):
        decode_command(good + b"\x00")
    with pytest.raises(ProtoError, match="trailing"):
        decode_command(b"\x01\x00\x01\x00\xff")


def test_floats_keep_float32_and_nan():
    _, got = decode_command(encode_command("PilotingState.AttitudeChanged", 0.1, math.nan, -math.pi))
    assert got["roll"] == pytest.approx(0.1, abs=1e-7) and got["roll"] != 0.1
    assert math.isnan(got["pitch"])
    _, got = decode_command(encode_command("PilotingState.AltitudeChanged", 0.1))
    assert got["altitude"] == 0.1  # double is exact


# --- PCMD -----------------------------------------------------------------------------------

def test_pcmd_payload_and_frame_bytes():
    payload = pcmd(10, -20, 30, -40, seq=7)
    assert payload == bytes([1, 0, 2, 0, 1, 10, 0xEC, 30, 0xD8, 0, 0, 0, 7])
    frame = pack_frame(Frame(DATA, BUF_C2D_NONACK, 42, payload))
    assert frame[:HEADER_SIZE] == bytes([2, 10, 42, 20, 0, 0, 0])
    assert len(frame) == 20 and frame[HEADER_SIZE:] == payload


def test_pcmd_clamps_flags_and_packs_seq_with_timestamp():
    _, a = decode_command(pcmd(250, -250, 101.4, -1000, seq=255, timestamp_ms=0x12345678))
    assert (a["flag"], a["roll"], a["pitch"], a["yaw"], a["gaz"]) == (1, 100, -100, 100, -100)
    assert a["timestampAndSeqNum"] == (255 << 24) | 0x345678
    _, a = decode_command(pcmd(0, 0, 50, 20, seq=0))
    assert a["flag"] == 0 and a["yaw"] == 50 and a["gaz"] == 20
    _, a = decode_command(pcmd(0, 0.4, 0, 0, seq=1))
    assert a["flag"] == 0 and a["pitch"] == 0  # rounds to zero: no tilt, no flag
    _, a = decode_command(pcmd(0, 3, 0, 0, seq=1))
    assert a["flag"] == 1
    for bad in ({"seq": 256}, {"seq": -1}, {"timestamp_ms": -5}):
        kw = {"seq": 0, **bad}
        with pytest.raises(ValueError):
            pcmd(0, 0, 0, 0, **kw)
    with pytest.raises(ValueError, match="roll_pct"):
        pcmd(math.nan, 0, 0, 0, 0)


# --- frames ---------------------------------------------------------------------------------

def test_ack_frame_bytes():
    ev = Frame(DATA_WITH_ACK, BUF_D2C_EVENT, 5, encode_command("CommonState.AllStatesChanged"))
    ack = ack_for(ev)
    assert ack == Frame(ACK, 254, 0, b"\x05")
    assert pack_frame(ack) == bytes([1, 254, 0, 8, 0, 0, 0, 5])
    counters = SeqCounters()
    assert [ack_for(ev, counters).seq for _ in range(3)] == [0, 1, 2]
    with pytest.raises(ValueError):
        ack_for(ack)  # an ack is never acked


def test_frame_validation():
    for kwargs in ({"type": 0}, {"type": 5}, {"buffer": 256}, {"seq": -1}, {"payload": "text"},
                   {"payload": b"x" * (MAX_FRAME_SIZE - HEADER_SIZE + 1)}):
        f = {"type": DATA, "buffer": 10, "seq": 0, "payload": b"", **kwargs}
        with pytest.raises(ValueError):
            Frame(**f)
    assert Frame(DATA, 10, 0, bytearray(b"ab")).payload == b"ab"


def test_multi_frame_datagram():
    frames = [
        Frame(DATA, BUF_D2C_NAV, 255, encode_command("PilotingState.SpeedChanged", 1.0, -2.0, 0.5)),
        Frame(DATA_WITH_ACK, BUF_D2C_EVENT, 0, encode_command("PilotingState.FlyingStateChanged", 2)),
        Frame(DATA, BUF_D2C_NAV, 0, b""),
    ]
    got, errors = unpack_datagram(b"".join(pack_frame(f) for f in frames))
    assert errors == [] and got == frames


def test_malformed_datagrams_report_errors_and_keep_earlier_frames():
    good = pack_frame(Frame(DATA, BUF_D2C_NAV, 1, b"abc"))
    cases = {
        "empty": b"",
        "3 bytes": b"\x02\x7f\x01",
        "size 2": bytes([2, 127, 1, 2, 0, 0, 0]) + b"zz",
        "size beyond datagram": bytes([2, 127, 1, 50, 0, 0, 0]) + b"short",
        "unknown type": bytes([9, 127, 1, 8, 0, 0, 0, 0]),
    }
    for what, data in cases.items():
        frames, errors = unpack_datagram(data)
        assert frames == [] and len(errors) == 1, what
        frames, errors = unpack_datagram(good + data + good)
        if data:
            assert frames == [Frame(DATA, BUF_D2C_NAV, 1, b"abc")] and len(errors) == 1, what
    assert "empty" in unpack_datagram(b"")[1][0]
    assert "unknown frame type 9" in unpack_datagram(cases["unknown type"])[1][0]
    assert "smaller than the header" in unpack_datagram(cases["size 2"])[1][0]
    assert "exceeds" in unpack_datagram(cases["size beyond datagram"])[1][0]
    assert unpack_datagram(None)[1]  # not bytes: an error, not an exception


def test_random_bytes_never_raise():
    rng = np.random.default_rng(20240611)
    reported = 0
    for _ in range(2000):
        n = int(rng.integers(0, 64))
        data = rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()
        frames, errors = unpack_datagram(data)
        reported += bool(errors)
        assert all(isinstance(e, str) for e in errors)
        assert sum(HEADER_SIZE + len(f.payload) for f in frames) <= n
        for f in frames:
            try:
                decode_command(f.payload)
            except ProtoError:
                pass
    assert reported > 1900  # random bytes are almost never a valid datagram


# --- sequence numbers -----------------------------------------------------------------------

def test_seq_counters_wrap_per_buffer():
    c = SeqCounters()
    seqs = [c.next(BUF_C2D_NONACK) for _ in range(258)]
    assert seqs[:3] == [0, 1, 2] and seqs[255:] == [255, 0, 1]
    assert c.next(BUF_C2D_ACK) == 0  # independent counter
    c.reset()
    assert c.next(BUF_C2D_NONACK) == 0


def test_dedup_duplicates_and_wrap():
    d = Dedup()
    assert d.is_new(BUF_D2C_EVENT, 254)
    assert not d.is_new(BUF_D2C_EVENT, 254)  # retransmission: ack again, do not apply
    assert d.is_new(BUF_D2C_EVENT, 255)
    assert d.is_new(BUF_D2C_EVENT, 0)  # wrap: new
    assert not d.is_new(BUF_D2C_EVENT, 0)
    assert d.is_new(BUF_D2C_NAV, 0)  # per buffer
    d.reset(BUF_D2C_EVENT)
    assert d.is_new(BUF_D2C_EVENT, 0)
    w = Dedup(window=3)
    assert w.is_new(1, 10) and w.is_new(1, 11)
    assert not w.is_new(1, 9) and not w.is_new(1, 11)  # within 3 behind the last
    assert w.is_new(1, 8)
    with pytest.raises(ValueError):
        Dedup(window=0)


# --- handshake ------------------------------------------------------------------------------

def test_handshake_request():
    req = json.loads(handshake_request(43210))
    assert req == {"controller_type": "agentd", "controller_name": "agentd", "d2c_port": 43210}
    with pytest.raises(ValueError):
        handshake_request(70000)


def test_handshake_reply_good_with_and_without_nul():
    raw = handshake_reply(54321, arstream_fragment_size=65000, nul=False)
    assert raw.endswith(b"}") and handshake_reply(54321, arstream_fragment_size=65000) == raw + b"\0"  # as the firmware
    for data in (raw, raw + b"\0"):
        reply = parse_handshake_reply(data)
        assert reply["c2d_port"] == 54321 and reply["status"] == 0
        assert reply["arstream_fragment_size"] == 65000


@pytest.mark.parametrize("data,match", [
    (b"not json", "not JSON"),
    (b"\xff\xfe", "not JSON"),
    (b"[1, 2]", "not a JSON object"),
    (b'{"c2d_port": 54321}', "no status"),
    (b'{"status": "0", "c2d_port": 54321}', "not an int"),
    (b'{"status": -3999, "c2d_port": 54321}', "busy"),
    (b'{"status": -4000}', "error"),
    (b'{"status": -3998}', "not ready"),
    (b'{"status": -3997}', "wrong product"),
    (b'{"status": 0}', "no c2d_port"),
    (b'{"status": 0, "c2d_port": 0}', "out of range"),
    (b'{"status": 0, "c2d_port": 65536}', "out of range"),
    (b'{"status": 0, "c2d_port": "54321"}', "out of range"),
])
def test_handshake_reply_errors(data, match):
    with pytest.raises(ProtoError, match=match):
        parse_handshake_reply(data)


def test_handshake_reply_for_emulator_carries_status():
    with pytest.raises(ProtoError, match="-3999 \\(busy\\)"):
        parse_handshake_reply(handshake_reply(54321, status=-3999))


# --- properties -----------------------------------------------------------------------------

_frames = st.builds(Frame, st.sampled_from([1, 2, 3, 4]), st.integers(0, 255), st.integers(0, 255),
                    st.binary(max_size=300))


@settings(max_examples=200, deadline=None)
@given(st.lists(_frames, max_size=6))
def test_property_pack_unpack_round_trip(frames):
    got, errors = unpack_datagram(b"".join(pack_frame(f) for f in frames))
    assert errors == ([] if frames else ["empty datagram"])
    assert got == frames


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_property_unpack_never_raises(data):
    frames, errors = unpack_datagram(data)
    assert isinstance(frames, list) and isinstance(errors, list)
    assert len(errors) <= 1


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=64))
def test_property_decode_command_raises_only_proto_error(data):
    try:
        name, args = decode_command(data)
    except ProtoError:
        return
    assert encode_command(name, *args.values()) == data or any(
        t == "float" and math.isnan(v) for (_, t), v in zip(COMMANDS[name][1], args.values()))


# --- found by tests/test_fuzz.py ----------------------------------------------------------

@pytest.mark.parametrize("data", [b"[" * 100_000, b'{"a":' * 50_000])
def test_handshake_reply_nested_too_deeply_is_a_proto_error(data):
    with pytest.raises(ProtoError, match="handshake reply is not JSON: nested too deeply"):
        parse_handshake_reply(data)  # json.loads raised RecursionError


@pytest.mark.parametrize("data", [[2, 127, 1, 7, 0, 0, 0], 7, (1, 2), "text", 1.5])
def test_unpack_datagram_reports_non_bytes(data):
    # bytes([2, 127, 1, 7, 0, 0, 0]) is a valid frame and bytes(7) seven zero bytes
    assert unpack_datagram(data) == ([], [f"not bytes: {type(data).__name__}"])
    good = bytes([2, 127, 1, 7, 0, 0, 0])
    assert unpack_datagram(bytearray(good))[0] == unpack_datagram(memoryview(good))[0] == [Frame(2, 127, 1, b"")]
