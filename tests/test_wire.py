"""Wire format: key expressions, message round trips, every rejection reason, fuzzing."""

from __future__ import annotations

import pickle
import threading

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from agentd.wire import (
    MAX_PAYLOAD_BYTES,
    REASONS,
    SCHEMA_VERSION,
    CmdMsg,
    DropCounter,
    PlanMsg,
    StateMsg,
    WireError,
    alive_key,
    cmd_key,
    decode,
    encode,
    is_valid_name,
    mocap_key,
    parse_agent_key,
    plan_key,
    state_key,
)

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def make_state(**kw) -> StateMsg:
    d = dict(sender="cf1", seq=3, tick=7, stamp_s=1712.5, position_m=[1.0, 2.0, 0.5],
             velocity_m_s=[0.1, -0.2, 0.0], offset_m=[0.0, 1.0, 0.0], mode="flying", controlled=True)
    d.update(kw)
    return StateMsg(**d)


def make_plan(**kw) -> PlanMsg:
    d = dict(sender="cf1", seq=4, tick=7, stamp_s=1712.5, plan_u_m_s=np.arange(30.0).reshape(10, 3) / 7,
             predicted_m=np.ones((20, 3)), status="solved", solve_time_s=0.004, iterations=25)
    d.update(kw)
    return PlanMsg(**d)


def make_cmd(**kw) -> CmdMsg:
    d = dict(sender="ground", seq=0, stamp_s=10.0, command="formation",
             offsets={"cf1": [1.0, 0.0, 0.0], "cf2": [-1.0, 0.0, 0.0]})
    d.update(kw)
    return CmdMsg(**d)


def raw(msg) -> dict:
    return msgpack.unpackb(encode(msg), raw=False)


def pack(d) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def reason_of(payload, expected="state", key_sender=None) -> str:
    with pytest.raises(WireError) as e:
        decode(payload, expected, key_sender)
    return e.value.reason


# --------------------------------------------------------------------------- keys


def test_key_builders():
    assert state_key("f1", "cf1") == "dmpc/f1/agent/cf1/state"
    assert plan_key("f1", "cf1") == "dmpc/f1/agent/cf1/plan"
    assert alive_key("f1", "cf_1.a-b") == "dmpc/f1/agent/cf_1.a-b/alive"
    assert cmd_key("f1", "formation") == "dmpc/f1/cmd/formation"
    assert mocap_key("f1", "cf1") == "dmpc/f1/mocap/cf1"
    for bad in ["", "-a", ".a", "a/b", "a*", "a b", "x" * 65, "a\n", 3]:
        with pytest.raises(ValueError):
            state_key("f1", bad)
        with pytest.raises(ValueError):
            cmd_key(bad, "start")
    assert is_valid_name("_a") and is_valid_name("x" * 64) and not is_valid_name("a\n")


def test_parse_agent_key():
    for kind, fn in [("state", state_key), ("plan", plan_key), ("alive", alive_key), ("mocap", mocap_key)]:
        assert parse_agent_key(fn("fleet.A", "cf-9")) == ("fleet.A", "cf-9", kind)
    for bad in ["dmpc/f/agent/cf1/other", "dmpc/f/agent/cf1", "dmpc/f/agent/cf1/state/x", "x/f/agent/a/state",
                "dmpc/-f/agent/a/state", "dmpc/f/agent/*/state", "dmpc/f/cmd/start", "dmpc/f/mocap/.a", "", None]:
        assert parse_agent_key(bad) is None


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("msg", [make_state(), make_state(mode="idle", controlled=False, stamp_s=0), make_plan(),
                                 make_cmd(), make_cmd(command="land", offsets={})], ids=repr)
def test_round_trip(msg):
    payload = encode(msg)
    d = msgpack.unpackb(payload, raw=False)
    assert d["type"] == type(msg).TYPE and d["v"] == SCHEMA_VERSION and d["from"] == msg.sender
    back = decode(payload, type(msg).TYPE, msg.sender)
    assert back == msg and type(back) is type(msg)
    for name in ["position_m", "velocity_m_s", "offset_m", "plan_u_m_s", "predicted_m"]:
        if hasattr(msg, name):
            a = getattr(back, name)
            assert a.dtype == np.float64 and not a.flags.writeable
            np.testing.assert_array_equal(a, getattr(msg, name))
    if isinstance(msg, CmdMsg):
        assert set(back.offsets) == set(msg.offsets)
        for k in msg.offsets:
            np.testing.assert_array_equal(back.offsets[k], msg.offsets[k])


def test_arrays_are_nested_float_lists_and_ints_accepted():
    d = raw(make_plan())
    assert isinstance(d["u"], list) and all(isinstance(x, float) for row in d["u"] for x in row)
    d["u"] = [[1, 2, 3]]  # ints where floats go
    d["t"] = 5
    m = decode(pack(d), "plan")
    assert m.plan_u_m_s.shape == (1, 3) and m.plan_u_m_s.dtype == np.float64 and m.stamp_s == 5.0


def test_messages_differ_and_are_frozen():
    a = make_state()
    assert a != make_state(position_m=[1.0, 2.0, 0.6]) and a == make_state()
    with pytest.raises(AttributeError):
        a.seq = 9  # type: ignore[misc]
    with pytest.raises(TypeError):
        encode({"type": "state"})  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        decode(encode(a), "bogus")


# --------------------------------------------------------------------------- rejections


def test_not_msgpack():
    assert reason_of(b"\xc1") == "not_msgpack"  # never-used byte
    assert reason_of(b"\x93\x01") == "not_msgpack"  # truncated array
    assert reason_of(encode(make_state()) + b"\x00") == "not_msgpack"  # trailing data
    assert reason_of("text") == "not_msgpack"  # type: ignore[arg-type]


def test_not_a_map():
    assert reason_of(pack([1, 2, 3])) == "not_a_map"
    assert reason_of(pack(3.5)) == "not_a_map"


def test_bad_version():
    d = raw(make_state())
    for v in [2, 0, "1", 1.0, True, None]:
        assert reason_of(pack({**d, "v": v})) == "bad_version"
    del d["v"]
    assert reason_of(pack(d)) == "bad_version"


def test_wrong_type_and_missing_type():
    assert reason_of(encode(make_plan()), "state") == "wrong_type"
    assert reason_of(encode(make_state()), "cmd") == "wrong_type"
    d = raw(make_state())
    del d["type"]
    assert reason_of(pack(d)) == "missing_field"


def test_missing_and_unknown_fields():
    d = raw(make_state())
    del d["vel"]
    assert reason_of(pack(d)) == "missing_field"
    assert reason_of(pack({**raw(make_state()), "extra": 1})) == "unknown_field"
    assert reason_of(pack({**raw(make_state()), 5: 1})) == "bad_field"  # a non-string map key


@pytest.mark.parametrize(
    "kind,field,value",
    [
        ("state", "seq", True),  # bool is not an int
        ("state", "seq", 1.0),  # float is not an int
        ("state", "seq", -1),
        ("state", "tick", "3"),
        ("state", "t", False),  # bool is not a number
        ("state", "p", [[1.0, 2.0], [3.0, 4.0]]),  # 2x2 position
        ("state", "p", [1.0, 2.0]),
        ("state", "vel", [1.0, True, 0.0]),
        ("state", "off", "abc"),
        ("state", "mode", "dancing"),
        ("state", "ctl", 1),
        ("state", "from", "-bad"),
        ("state", "from", 7),
        ("plan", "u", []),
        ("plan", "u", [[1.0, 2.0, 3.0, 4.0]]),
        ("plan", "u", [1.0, 2.0, 3.0]),
        ("plan", "st", "great"),
        ("plan", "solve", -0.1),
        ("plan", "it", 2.5),
        ("cmd", "cmd", "explode"),
        ("cmd", "offs", {}),  # formation needs offsets
        ("cmd", "offs", {"a b": [0, 0, 0]}),
        ("cmd", "offs", [1, 2]),
    ],
)
def test_bad_field(kind, field, value):
    msg = {"state": make_state, "plan": make_plan, "cmd": make_cmd}[kind]()
    assert reason_of(pack({**raw(msg), field: value}), kind) == "bad_field"


def test_cmd_offsets_only_for_formation():
    d = raw(make_cmd(command="hold", offsets={}))
    d["offs"] = {"cf1": [0.0, 0.0, 1.0]}
    assert reason_of(pack(d), "cmd") == "bad_field"


@pytest.mark.parametrize("kind,field,value", [
    ("state", "t", float("nan")),
    ("state", "t", float("inf")),
    ("state", "p", [0.0, float("nan"), 0.0]),
    ("plan", "pred", [[0.0, 0.0, float("-inf")]]),
    ("plan", "solve", float("nan")),
    ("cmd", "offs", {"cf1": [float("nan"), 0, 0]}),
])
def test_non_finite(kind, field, value):
    msg = {"state": make_state, "plan": make_plan, "cmd": make_cmd}[kind]()
    assert reason_of(pack({**raw(msg), field: value}), kind) == "non_finite"


def test_too_large():
    big = pack({**raw(make_state()), "pad": "x" * (100 * 1024)})
    assert len(big) > MAX_PAYLOAD_BYTES and reason_of(big) == "too_large"
    assert reason_of(b"\x00" * (MAX_PAYLOAD_BYTES + 1)) == "too_large"
    assert reason_of(pack({**raw(make_plan()), "u": [[0.0, 0.0, 0.0]] * 65}), "plan") == "too_large"
    assert reason_of(pack({**raw(make_plan()), "pred": [[0.0, 0.0, 0.0]] * 257}), "plan") == "too_large"  # unpack limit
    assert reason_of(pack({**raw(make_state()), "from": "a" * 5000})) == "too_large"  # max_str_len
    assert reason_of(pack({**raw(make_state()), "p": b"\x00" * 24})) == "too_large"  # no bin allowed
    offs = {f"a{i}": [0.0, 0.0, 0.0] for i in range(300)}
    assert reason_of(pack({**raw(make_cmd()), "offs": offs}), "cmd") == "too_large"
    with pytest.raises(WireError) as e:
        make_plan(predicted_m=np.zeros((257, 3)))
    assert e.value.reason == "too_large"


def test_sender_mismatch():
    payload = encode(make_state(sender="cf1"))
    assert reason_of(payload, "state", key_sender="cf2") == "sender_mismatch"
    assert decode(payload, "state", key_sender="cf1").sender == "cf1"


def test_constructor_validates_too():
    with pytest.raises(WireError, match="bad_field"):
        make_state(position_m=np.array([True, False, True]))
    with pytest.raises(WireError, match="bad_version"):
        make_state(v=2)
    with pytest.raises(WireError, match="non_finite"):
        make_plan(solve_time_s=float("inf"))


def test_wire_error_is_value_error_and_picklable():
    e = WireError("bad_field", "seq: nope", "seq")
    assert isinstance(e, ValueError) and str(e) == "bad_field: seq: nope"
    e2 = pickle.loads(pickle.dumps(e))
    assert (e2.reason, e2.detail, e2.field) == ("bad_field", "seq: nope", "seq")
    assert len(set(REASONS)) == len(REASONS)


# --------------------------------------------------------------------------- drop counter


def test_drop_counter_threads():
    c = DropCounter()

    def work():
        for i in range(500):
            c.add(f"k{i % 2}", "bad_field" if i % 5 else WireError("non_finite"))

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    snap = c.snapshot()
    assert snap["total"] == 2000
    assert snap["by_reason"] == {"bad_field": 1600, "non_finite": 400}
    assert sum(sum(v.values()) for v in snap["by_key"].values()) == 2000
    snap["by_reason"]["x"] = 1
    assert "x" not in c.snapshot()["by_reason"]


# --------------------------------------------------------------------------- fuzz


def _decode_any(payload: bytes) -> None:
    for kind in ("state", "plan", "cmd"):
        try:
            decode(payload, kind, "cf1")
        except WireError as e:
            assert e.reason in REASONS


@FUZZ
@given(st.binary(max_size=300))
def test_fuzz_random_bytes(data):
    _decode_any(data)


_leaf = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**63), max_value=2**64 - 1), st.floats(),
    st.text(max_size=8), st.binary(max_size=8),
)
_tree = st.recursive(_leaf, lambda ch: st.lists(ch, max_size=5) | st.dictionaries(st.text(max_size=5), ch, max_size=5),
                     max_leaves=20)
_WIRE_KEYS = ["type", "v", "from", "seq", "tick", "t", "p", "vel", "off", "mode", "ctl", "u", "pred", "st",
              "solve", "it", "cmd", "offs"]


@FUZZ
@given(_tree)
def test_fuzz_random_structures(obj):
    _decode_any(pack(obj))


@FUZZ
@given(st.sampled_from([make_state, make_plan, make_cmd]), st.sampled_from(_WIRE_KEYS), _tree, st.booleans())
def test_fuzz_mutated_messages(make, key, value, drop):
    d = raw(make())
    if drop:
        d.pop(key, None)
    else:
        d[key] = value
    _decode_any(pack(d))


_fin = st.floats(allow_nan=False, allow_infinity=False)
_vec = st.lists(_fin, min_size=3, max_size=3)
_ids = st.from_regex(r"\A[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}\Z")
_u64 = st.integers(min_value=0, max_value=2**63 - 1)


@FUZZ
@given(_ids, _u64, _u64, _fin, _vec, _vec, _vec, st.sampled_from(["idle", "flying", "hold", "land", "fallback"]),
       st.booleans())
def test_fuzz_state_round_trip(sender, seq, tick, t, p, v, off, mode, ctl):
    m = StateMsg(sender=sender, seq=seq, tick=tick, stamp_s=t, position_m=p, velocity_m_s=v, offset_m=off,
                 mode=mode, controlled=ctl)
    assert decode(encode(m), "state", sender) == m


@FUZZ
@given(st.integers(1, 64), st.integers(1, 256), st.data())
def test_fuzz_plan_round_trip(L, P, data):
    rows = lambda n: data.draw(hnp.arrays(np.float64, (n, 3), elements=_fin))  # noqa: E731
    m = make_plan(plan_u_m_s=rows(L), predicted_m=rows(P), stamp_s=data.draw(_fin),
                  solve_time_s=data.draw(st.floats(0, 1e9)), iterations=data.draw(_u64))
    back = decode(encode(m), "plan", "cf1")
    assert back == m and back.plan_u_m_s.shape == (L, 3) and back.predicted_m.shape == (P, 3)


@FUZZ
@given(st.dictionaries(_ids, _vec, min_size=1, max_size=20), _fin)
def test_fuzz_cmd_round_trip(offsets, t):
    m = make_cmd(offsets=offsets, stamp_s=t)
    assert decode(encode(m), "cmd") == m
