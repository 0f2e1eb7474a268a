"""Wire format: key expressions, message round trips, every rejection reason, fuzzing."""

from __future__ import annotations

import pickle
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from agentd.config.mission import load_mission, mission_to_dict
from agentd.bus.wire import (
    MAX_AGENTS,
    MAX_PAYLOAD_BYTES,
    MAX_REASON_LEN,
    MAX_WAYPOINTS,
    MODES,
    REASONS,
    SCHEMA_VERSION,
    CmdMsg,
    ConfigMsg,
    DropCounter,
    PlanMsg,
    StateMsg,
    StatusMsg,
    TruthMsg,
    WireError,
    alive_key,
    cmd_key,
    config_key,
    decode,
    encode,
    is_valid_name,
    mocap_key,
    parse_agent_key,
    path_seq_of,
    planned_position,
    state_key,
    status_key,
)

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def make_state(**kw) -> StateMsg:
    d = dict(sender="cf1", seq=3, tick=7, stamp_s=1712.5, position_m=[1.0, 2.0, 0.5],
             velocity_m_s=[0.1, -0.2, 0.0], offset_m=[0.0, 1.0, 0.0], mode="flying", controlled=True)
    d.update(kw)
    return StateMsg(**d)


def make_plan(**kw) -> StateMsg:
    """A state carrying a plan of 10 inputs and 20 predicted positions (wire version 4)."""
    d = dict(plan_u_m_s=np.arange(30.0).reshape(10, 3) / 7, predicted_m=np.ones((20, 3)), status="solved",
             solve_time_s=0.004, iterations=25)
    d.update(kw)
    return make_state(**d)


def make_cmd(**kw) -> CmdMsg:
    d = dict(sender="ground", seq=0, stamp_s=10.0, command="formation",
             offsets={"cf1": [1.0, 0.0, 0.0], "cf2": [-1.0, 0.0, 0.0]})
    d.update(kw)
    return CmdMsg(**d)


def make_status(**kw) -> StatusMsg:
    d = dict(sender="cf1", seq=5, stamp_s=1713.0, mode="flying", driver="kinematic", driver_healthy=True,
             ticks=1200, deadline_misses=2, fallbacks=1, lag99_s=0.0004, age50_s=0.011, age99_s=0.02,
             links={"cf2": (1190, 3, 1195), "cf3": (0, 0, 0)}, drops={"bad_field": 2, "non_finite": 1},
             alive=("cf2", "cf3"))
    d.update(kw)
    return StatusMsg(**d)


MISSION_DIR = Path(__file__).resolve().parents[1] / "deploy" / "missions"
MISSION_DICT = mission_to_dict(load_mission(MISSION_DIR / "formation-4-post.toml"))


def make_config(**kw) -> ConfigMsg:
    d = dict(sender="cf1", seq=0, stamp_s=1713.0, driver="kinematic", mission=MISSION_DICT)
    d.update(kw)
    return ConfigMsg(**d)


def make_goto(**kw) -> CmdMsg:
    d = dict(sender="op", seq=9, stamp_s=20.0, command="goto", points_m=[[3.0, 1.0, 1.5]], speed_m_s=0.5)
    d.update(kw)
    return CmdMsg(**d)


def make_path(**kw) -> CmdMsg:
    d = dict(sender="op", seq=10, stamp_s=21.0, command="path", points_m=[[1.0, 0.0, 1.0], [2.0, 1.0, 1.0], [0.0, 0.0, 1.0]],
             times_s=(2.0, 4.0, 7.5), headings_deg=(0.0, 90.0, 180.0))
    d.update(kw)
    return CmdMsg(**d)


MAKERS = {"state": make_state, "cmd": make_cmd, "status": make_status, "config": make_config}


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
    for kind, fn in [("state", state_key), ("alive", alive_key), ("mocap", mocap_key)]:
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
    m = decode(pack(d), "state")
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
    for v in [SCHEMA_VERSION + 1, SCHEMA_VERSION - 1, 0, str(SCHEMA_VERSION), float(SCHEMA_VERSION), True, None]:
        assert reason_of(pack({**d, "v": v})) == "bad_version"
    del d["v"]
    assert reason_of(pack(d)) == "bad_version"


def test_wrong_type_and_missing_type():
    assert reason_of(encode(make_truth()), "state") == "wrong_type"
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
    msg = {"state": make_state, "plan": make_plan, "cmd": make_cmd}[kind]()  # "plan": a state's plan fields
    assert reason_of(pack({**raw(msg), field: value}), msg.TYPE) == "bad_field"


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
    msg = {"state": make_state, "plan": make_plan, "cmd": make_cmd}[kind]()  # "plan": a state's plan fields
    assert reason_of(pack({**raw(msg), field: value}), msg.TYPE) == "non_finite"


def test_too_large():
    big = pack({**raw(make_state()), "pad": "x" * (100 * 1024)})
    assert len(big) > MAX_PAYLOAD_BYTES and reason_of(big) == "too_large"
    assert reason_of(b"\x00" * (MAX_PAYLOAD_BYTES + 1)) == "too_large"
    assert reason_of(pack({**raw(make_plan()), "u": [[0.0, 0.0, 0.0]] * 65})) == "too_large"
    assert reason_of(pack({**raw(make_plan()), "pred": [[0.0, 0.0, 0.0]] * 257})) == "too_large"  # unpack limit
    assert reason_of(pack({**raw(make_state()), "from": "a" * 5000})) == "bad_field"  # a string within limits, not an id
    assert reason_of(pack({**raw(make_state()), "mode": "a" * (MAX_PAYLOAD_BYTES + 1)})) == "too_large"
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
        make_state(v=SCHEMA_VERSION + 1)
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
    for kind in MAKERS:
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
_WIRE_KEYS = ["type", "v", "from", "seq", "tick", "t", "p", "vel", "off", "mode", "ctl", "pseq", "ref", "hdg", "u",
              "pred", "st", "solve", "it", "work", "slack", "cmd", "offs", "pts", "speed", "times", "hdgs", "why", "drv",
              "drv_ok", "ticks", "miss", "fb", "lag99", "age50", "age99", "links", "drops", "alive", "mission"]


@FUZZ
@given(_tree)
def test_fuzz_random_structures(obj):
    _decode_any(pack(obj))


@FUZZ
@given(st.sampled_from(list(MAKERS.values())), st.sampled_from(_WIRE_KEYS), _tree, st.booleans())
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
    back = decode(encode(m), "state", "cf1")
    assert back == m and back.plan_u_m_s.shape == (L, 3) and back.predicted_m.shape == (P, 3)


@FUZZ
@given(st.dictionaries(_ids, _vec, min_size=1, max_size=20), _fin)
def test_fuzz_cmd_round_trip(offsets, t):
    m = make_cmd(offsets=offsets, stamp_s=t)
    assert decode(encode(m), "cmd") == m


# --------------------------------------------------------------------------- status and config


def test_status_and_config_keys():
    assert status_key("f1", "cf1") == "dmpc/f1/agent/cf1/status"
    assert config_key("f1", "cf1") == "dmpc/f1/agent/cf1/config"
    for kind, fn in [("status", status_key), ("config", config_key)]:
        assert parse_agent_key(fn("fleet.A", "cf-9")) == ("fleet.A", "cf-9", kind)
    for bad in ["", "-a", "a/b", 3]:
        with pytest.raises(ValueError):
            status_key("f1", bad)
        with pytest.raises(ValueError):
            config_key(bad, "cf1")


@pytest.mark.parametrize("msg", [
    make_status(),
    make_status(mode="idle", driver_healthy=False, ticks=0, deadline_misses=0, fallbacks=0, lag99_s=0, age50_s=0,
                age99_s=0, links={}, drops={}, alive=()),
    make_status(links={f"a{i}": (i, 0, i) for i in range(MAX_AGENTS)}, alive=tuple(f"a{i}" for i in range(MAX_AGENTS)),
                drops={r: 1 for r in REASONS}),
    make_config(),
    make_config(mission={"anything": [1, "two", {"three": 3.0}]}, driver="mavlink_2"),
], ids=lambda m: f"{type(m).__name__}-{len(getattr(m, 'links', ())) or len(getattr(m, 'mission', ()))}")
def test_status_and_config_round_trip(msg):
    payload = encode(msg)
    d = msgpack.unpackb(payload, raw=False)
    assert d["type"] == type(msg).TYPE and d["v"] == SCHEMA_VERSION and d["from"] == msg.sender
    back = decode(payload, type(msg).TYPE, msg.sender)
    assert back == msg and type(back) is type(msg)
    if isinstance(msg, StatusMsg):
        assert dict(back.links) == dict(msg.links) and all(type(v) is tuple for v in back.links.values())
        assert dict(back.drops) == dict(msg.drops) and back.alive == msg.alive and type(back.alive) is tuple
        assert isinstance(d["links"], dict) and all(isinstance(v, list) for v in d["links"].values())


def test_status_fields_are_normalised_and_read_only():
    m = make_status(links={"cf2": [1, 2, 3]}, alive=["cf2"], ticks=np.int64(7), lag99_s=np.float32(0.5))
    assert m.links["cf2"] == (1, 2, 3) and m.alive == ("cf2",)
    assert type(m.ticks) is int and type(m.lag99_s) is float
    with pytest.raises(TypeError):
        m.links["cf9"] = (0, 0, 0)  # type: ignore[index]
    with pytest.raises(TypeError):
        m.drops["x"] = 1  # type: ignore[index]
    with pytest.raises(AttributeError):
        m.ticks = 3  # type: ignore[misc]
    assert m != make_status() and make_status() == make_status()


@pytest.mark.parametrize("path", sorted(MISSION_DIR.glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_mission_fits_in_a_config_message(path):
    m = make_config(mission=mission_to_dict(load_mission(path)))
    back = decode(encode(m), "config", "cf1")
    assert back == m and back.mission["mission"]["name"] == path.stem


STATUS_BAD = [
    ("mode", "dancing"), ("mode", None),
    ("drv", "-bad"), ("drv", 5), ("drv", ""), ("drv", "a/b"),
    ("drv_ok", 1), ("drv_ok", "true"), ("drv_ok", None),
    ("ticks", -1), ("ticks", 1.5), ("ticks", True), ("ticks", "3"), ("ticks", 2**63),
    ("miss", -1), ("miss", 2.0), ("fb", -3), ("fb", False),
    ("lag99", -0.1), ("lag99", "0.1"), ("lag99", True), ("age50", -1e-9), ("age99", [0.1]),
    ("links", []), ("links", "cf2"), ("links", {"a b": [1, 1, 1]}), ("links", {"": [1, 1, 1]}),
    ("links", {5: [1, 1, 1]}), ("links", {"cf2": [1, 2]}), ("links", {"cf2": [1, 2, 3, 4]}),
    ("links", {"cf2": [1, -2, 3]}), ("links", {"cf2": [1, 2.0, 3]}), ("links", {"cf2": [True, 1, 1]}),
    ("links", {"cf2": "abc"}), ("links", {"cf2": 3}), ("links", {"cf2": {"a": 1}}),
    ("drops", []), ("drops", {"bad_field": -1}), ("drops", {"x y": 1}), ("drops", {"bad_field": 1.5}),
    ("drops", {"bad_field": None}), ("drops", {7: 1}),
    ("alive", "cf2"), ("alive", ["a b"]), ("alive", [5]), ("alive", {"cf2": 1}), ("alive", [None]),
    ("from", "-x"), ("from", 3), ("seq", -1),
]


@pytest.mark.parametrize("field,value", STATUS_BAD, ids=repr)
def test_status_bad_field(field, value):
    assert reason_of(pack({**raw(make_status()), field: value}), "status") == "bad_field"


CONFIG_BAD = [
    ("drv", "-bad"), ("drv", 5), ("drv", None), ("drv", "x" * 65),
    ("mission", {}), ("mission", []), ("mission", "formation-4-post"), ("mission", None), ("mission", {5: 1}),
    ("mission", [["a", 1]]), ("from", ".x"), ("seq", 1.0),
]


@pytest.mark.parametrize("field,value", CONFIG_BAD, ids=repr)
def test_config_bad_field(field, value):
    assert reason_of(pack({**raw(make_config()), field: value}), "config") == "bad_field"


def test_config_checks_only_the_shape_of_the_mission():
    m = make_config(mission={"mission": {"name": float("nan")}, "x": [None, True]})
    assert decode(encode(m), "config", "cf1").mission["x"] == [None, True]


@pytest.mark.parametrize("field,value", [
    ("t", float("nan")), ("t", float("inf")), ("lag99", float("nan")), ("age50", float("inf")),
    ("age99", float("-inf")),
])
def test_status_non_finite(field, value):
    assert reason_of(pack({**raw(make_status()), field: value}), "status") == "non_finite"


def test_config_non_finite_stamp():
    assert reason_of(pack({**raw(make_config()), "t": float("nan")}), "config") == "non_finite"


@pytest.mark.parametrize("kind", ["status", "config"])
def test_status_and_config_header_checks(kind):
    d = raw(MAKERS[kind]())
    for v in [SCHEMA_VERSION + 1, str(SCHEMA_VERSION), True, None]:
        assert reason_of(pack({**d, "v": v}), kind) == "bad_version"
    assert reason_of(encode(make_state()), kind) == "wrong_type"
    assert reason_of(encode(MAKERS[kind]()), "state") == "wrong_type"
    assert reason_of(pack({**d, "extra": 1}), kind) == "unknown_field"
    for key in d:
        if key not in ("type", "v"):
            short = dict(d)
            del short[key]
            assert reason_of(pack(short), kind) == "missing_field", key


def test_status_too_large():
    many = {f"a{i}": [1, 0, 0] for i in range(MAX_AGENTS + 1)}
    assert reason_of(pack({**raw(make_status()), "links": many}), "status") == "too_large"
    assert reason_of(pack({**raw(make_status()), "drops": {f"r{i}": 1 for i in range(MAX_AGENTS + 1)}}), "status") == "too_large"
    assert reason_of(pack({**raw(make_status()), "alive": [f"a{i}" for i in range(MAX_AGENTS + 1)]}), "status") == "too_large"
    with pytest.raises(WireError) as e:
        make_status(links={k: tuple(v) for k, v in many.items()})
    assert (e.value.reason, e.value.field) == ("too_large", "links")
    with pytest.raises(WireError) as e:
        make_status(drops={f"r{i}": 1 for i in range(MAX_AGENTS + 1)})
    assert (e.value.reason, e.value.field) == ("too_large", "drops")
    with pytest.raises(WireError) as e:  # the constructor says bad_field here, decode too_large (unpack limit)
        make_status(alive=tuple(f"a{i}" for i in range(MAX_AGENTS + 1)))
    assert e.value.field == "alive"


def test_config_too_large():
    big = {"mission": {"description": "x" * 1000}, **{f"k{i}": "y" * 1000 for i in range(70)}}
    with pytest.raises(WireError) as e:
        encode(make_config(mission=big))
    assert e.value.reason == "too_large"


@pytest.mark.parametrize("kind", ["status", "config"])
def test_status_and_config_sender_mismatch(kind):
    payload = encode(MAKERS[kind](sender="cf1"))
    assert reason_of(payload, kind, key_sender="cf2") == "sender_mismatch"
    assert decode(payload, kind, key_sender="cf1").sender == "cf1"


def test_status_and_config_constructors_validate():
    with pytest.raises(WireError, match="bad_field"):
        make_status(ticks=-1)
    with pytest.raises(WireError, match="non_finite"):
        make_status(age99_s=float("nan"))
    with pytest.raises(WireError, match="bad_version"):
        make_status(v=0)
    with pytest.raises(WireError, match="bad_field"):
        make_status(links={"cf2": (1, 2)})
    with pytest.raises(WireError, match="bad_field"):
        make_config(mission={})
    with pytest.raises(WireError, match="bad_field"):
        make_config(driver="no such/driver")
    with pytest.raises(WireError, match="bad_field"):
        make_config(sender="")


_reasons = st.sampled_from(REASONS)


@FUZZ
@given(_ids, _u64, _fin, st.sampled_from(MODES), _ids, st.booleans(), _u64, _u64, _u64,
       st.lists(st.floats(0, 1e9), min_size=3, max_size=3),
       st.dictionaries(_ids, st.tuples(_u64, _u64, _u64), max_size=10),
       st.dictionaries(_reasons, _u64, max_size=len(REASONS)),
       st.lists(_ids, max_size=10))
def test_fuzz_status_round_trip(sender, seq, t, mode, drv, ok, ticks, miss, fb, times, links, drops, alive):
    m = StatusMsg(sender=sender, seq=seq, stamp_s=t, mode=mode, driver=drv, driver_healthy=ok, ticks=ticks,
                  deadline_misses=miss, fallbacks=fb, lag99_s=times[0], age50_s=times[1], age99_s=times[2],
                  links=links, drops=drops, alive=tuple(alive))
    assert decode(encode(m), "status", sender) == m


_json = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**63 - 1) | _fin | st.text(max_size=20),
    lambda ch: st.lists(ch, max_size=5) | st.dictionaries(st.text(max_size=8), ch, max_size=5),
    max_leaves=30,
)


@FUZZ
@given(_ids, _ids, st.dictionaries(st.text(max_size=8), _json, min_size=1, max_size=6))
def test_fuzz_config_round_trip(sender, drv, mission):
    m = make_config(sender=sender, driver=drv, mission=mission)
    assert decode(encode(m), "config", sender) == m


# --------------------------------------------------------------------------- found by tests/test_fuzz.py


def test_an_unpack_limit_names_the_key_holding_the_value():
    with pytest.raises(WireError) as e:
        decode(pack({**raw(make_plan()), "pred": [[0.0, 0.0, 0.0]] * 257}), "state")
    assert (e.value.reason, e.value.detail.split(":")[0]) == ("too_large", "pred")
    with pytest.raises(WireError) as e:
        decode(pack({**raw(make_state()), "mode": b"flying"}), "state")
    assert (e.value.reason, e.value.detail.split(":")[0]) == ("too_large", "mode")
    with pytest.raises(WireError) as e:
        decode(pack({**raw(make_state()), "extra": {f"k{i}": 0 for i in range(300)}}), "state")
    assert (e.value.reason, e.value.detail.split(":")[0]) == ("too_large", "extra")
    with pytest.raises(WireError) as e:
        decode(pack([0] * 300), "state")
    assert (e.value.reason, e.value.detail.split(":")[0]) == ("too_large", "top level")


def test_a_length_header_promising_more_than_there_is_is_not_msgpack():
    # b"\xdc\x01\x01": an array of 257 elements, then nothing: it was "too_large"
    assert reason_of(b"\xdc\x01\x01") == "not_msgpack"
    assert reason_of(b"\xde\x01\x01\xa1a") == "not_msgpack"


def test_an_empty_unknown_key_is_shown():
    with pytest.raises(WireError) as e:
        decode(pack({**raw(make_state()), "": 1}), "state")
    assert e.value.reason == "unknown_field" and str(e.value) == 'unknown_field: ""'


def test_config_mission_nesting_is_limited_whatever_the_stack():
    deep: list = [1]
    for _ in range(40):
        deep = [deep]
    with pytest.raises(WireError) as e:
        decode(pack({**raw(make_config()), "mission": {"x": deep}}), "config")
    # it used to depend on the caller's stack: a RecursionError inside deepcopy, without a field
    assert (e.value.reason, e.value.field) == ("bad_field", "mission") and "nested deeper than 32" in str(e.value)
    ok: list = [1]
    for _ in range(20):
        ok = [ok]
    assert decode(pack({**raw(make_config()), "mission": {"x": ok}}), "config").mission["x"] == ok


# --------------------------------------------------------------------------- the formation's path (schema 3)


@pytest.mark.parametrize("msg", [
    make_state(path_seq=0, reference_m=[2.0, 1.0, 1.0], heading_rad=0.5),
    make_state(path_seq=2**63 - 1, reference_m=np.array([0, 0, 1]), heading_rad=-3.0),
    make_goto(), make_goto(headings_deg=(45.0,)), make_goto(speed_m_s=0.0, times_s=(3.0,)),
    make_path(), make_path(times_s=(), speed_m_s=1.0, headings_deg=()),
    make_path(points_m=np.zeros((64, 3)), times_s=tuple(float(i + 1) for i in range(64)), headings_deg=()),
    make_cmd(command="hold", offsets={}, reason="a2: 0.83 m behind its moving slot for 1.0 s (blocked?)"),
    make_cmd(command="land", offsets={}, reason="é" * 200),
], ids=lambda m: f"{type(m).__name__}-{getattr(m, 'command', '')}")
def test_path_fields_round_trip(msg):
    payload = encode(msg)
    back = decode(payload, type(msg).TYPE, msg.sender)
    assert back == msg and encode(back) == payload
    if isinstance(msg, CmdMsg):
        assert back.points_m.dtype == np.float64 and not back.points_m.flags.writeable
        assert type(back.times_s) is tuple and type(back.headings_deg) is tuple and type(back.speed_m_s) is float
    else:
        assert not back.reference_m.flags.writeable and type(back.path_seq) is int


def test_path_fields_default_to_no_path():
    """Code that builds a state or a command without them (every sender before schema 3) gets
    no path: path_seq -1, the reference at the position, heading 0; a command with empty
    waypoints, timing and reason. On the wire every key is still given."""
    st = make_state()
    assert st.path_seq == -1 and np.array_equal(st.reference_m, st.position_m) and st.heading_rad == 0.0
    d = raw(st)
    assert d["pseq"] == -1 and d["ref"] == [1.0, 2.0, 0.5] and d["hdg"] == 0.0
    c = make_cmd(command="start", offsets={})
    assert c.points_m.shape == (0, 3) and c.speed_m_s == 0.0 and c.times_s == () and c.headings_deg == () and c.reason == ""
    d = raw(c)
    assert (d["pts"], d["speed"], d["times"], d["hdgs"], d["why"]) == ([], 0.0, [], [], "")
    for kind, msg, key in (("state", st, "ref"), ("cmd", c, "pts")):
        assert reason_of(pack({**raw(msg), key: None}), kind) == "bad_field"  # None is the code's default, not a wire value
        short = raw(msg)
        del short[key]
        assert reason_of(pack(short), kind) == "missing_field"


def test_path_seq_of_is_the_same_everywhere_and_never_none_or_the_missions():
    a, b = make_goto(), make_goto()
    assert path_seq_of(a) == path_seq_of(b) == path_seq_of(decode(encode(a), "cmd"))
    assert path_seq_of(make_goto(seq=10)) != path_seq_of(a) != path_seq_of(make_goto(sender="op2"))
    seqs = {path_seq_of(make_goto(seq=i)) for i in range(2000)}
    assert len(seqs) == 2000 and min(seqs) >= 1 and max(seqs) < 2**62
    make_state(path_seq=max(seqs))  # a state can carry it


CMD_PATH_BAD = [
    # (maker, wire key, value, the field the error names)
    (make_goto, "pts", [], "points_m"),  # goto needs its waypoint
    (make_goto, "pts", [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]], "points_m"),  # ... exactly one
    (make_goto, "pts", [0.0, 0.0, 1.0], "points_m"),  # rows, not a vector
    (make_goto, "pts", [[0.0, 1.0]], "points_m"),
    (make_goto, "pts", [[0.0, True, 1.0]], "points_m"),
    (make_goto, "speed", 0.0, "speed_m_s"),  # neither speed nor times
    (make_goto, "speed", -1.0, "speed_m_s"),
    (make_goto, "speed", 51.0, "speed_m_s"),
    (make_goto, "speed", "fast", "speed_m_s"),
    (make_goto, "times", [2.0], "speed_m_s"),  # both speed and times
    (make_goto, "hdgs", [0.0, 1.0], "headings_deg"),  # one heading per waypoint
    (make_goto, "hdgs", [1e9], "headings_deg"),
    (make_goto, "hdgs", "north", "headings_deg"),
    (make_goto, "why", "because", "reason"),  # only hold and land carry a reason
    (make_goto, "offs", {"a1": [0.0, 0.0, 0.0]}, "offsets"),
    (make_path, "times", [2.0, 4.0], "times_s"),  # one per waypoint
    (make_path, "times", [0.0, 4.0, 7.5], "times_s"),  # after the command
    (make_path, "times", [2.0, 2.0, 7.5], "times_s"),  # increasing
    (make_path, "times", [2.0, 4.0, 1e6], "times_s"),  # within a day
    (make_path, "times", [2.0, "4", 7.5], "times_s"),
    (make_path, "times", {"0": 1.0}, "times_s"),
    (make_path, "hdgs", [0.0], "headings_deg"),
    (make_path, "cmd", "start", "points_m"),  # a start has no waypoints
    (make_cmd, "pts", [[0.0, 0.0, 1.0]], "points_m"),  # a formation change neither
    (make_cmd, "speed", 1.0, "speed_m_s"),
    (make_cmd, "times", [1.0], "times_s"),
    (make_cmd, "hdgs", [1.0], "headings_deg"),
    (make_cmd, "why", "x", "reason"),
    (make_cmd, "why", 5, "reason"),
]


@pytest.mark.parametrize("make,key,value,field", CMD_PATH_BAD, ids=[f"{m.__name__[5:]}-{k}-{v!r:.30}" for m, k, v, _f in CMD_PATH_BAD])
def test_path_command_rejections_name_the_field(make, key, value, field):
    with pytest.raises(WireError) as e:
        decode(pack({**raw(make()), key: value}), "cmd")
    assert e.value.reason == "bad_field" and e.value.field.split("[")[0] == field, str(e.value)


def test_path_command_limits_and_non_finite_values():
    n = MAX_WAYPOINTS + 1
    for key, value, field in (("pts", [[0.0, 0.0, 1.0]] * n, "points_m"), ("times", [float(i + 1) for i in range(n)], "times_s"),
                              ("hdgs", [0.0] * n, "headings_deg")):
        with pytest.raises(WireError) as e:
            decode(pack({**raw(make_path()), key: value}), "cmd")
        assert (e.value.reason, e.value.field) == ("too_large", field)
    hold = make_cmd(command="hold", offsets={})
    with pytest.raises(WireError) as e:
        decode(pack({**raw(hold), "why": "x" * (MAX_REASON_LEN + 1)}), "cmd")
    assert (e.value.reason, e.value.field) == ("too_large", "reason")
    for bad in ("line one\nforged line two", "tab\there", "\x1b[31mred", "nul\0"):  # nothing that would forge a log line
        with pytest.raises(WireError) as e:
            decode(pack({**raw(hold), "why": bad}), "cmd")
        assert (e.value.reason, e.value.field) == ("bad_field", "reason")
    for key, value, field in (("pts", [[0.0, float("nan"), 1.0]], "points_m"), ("speed", float("inf"), "speed_m_s"),
                              ("times", [float("nan")], "times_s"), ("hdgs", [float("-inf")], "headings_deg")):
        with pytest.raises(WireError) as e:
            decode(pack({**raw(make_goto()), key: value}), "cmd")
        assert e.value.reason == "non_finite" and e.value.field.split("[")[0] == field, str(e.value)


@pytest.mark.parametrize("key,value,reason", [
    ("pseq", -2, "bad_field"), ("pseq", 2**63, "bad_field"), ("pseq", 1.0, "bad_field"), ("pseq", True, "bad_field"),
    ("pseq", None, "bad_field"), ("ref", [1.0, 2.0], "bad_field"), ("ref", "here", "bad_field"),
    ("ref", [0.0, float("nan"), 1.0], "non_finite"), ("hdg", float("inf"), "non_finite"), ("hdg", "north", "bad_field"),
    ("hdg", False, "bad_field"),
])
def test_state_path_fields_rejected(key, value, reason):
    with pytest.raises(WireError) as e:
        decode(pack({**raw(make_state(path_seq=0)), key: value}), "state")
    assert e.value.reason == reason and e.value.field in ("path_seq", "reference_m", "heading_rad"), str(e.value)


def test_every_wire_key_is_in_the_recordings_schema():
    """The JSON Schema a recording stores per channel lists exactly the keys on the wire."""
    import json

    from agentd.bus import wire
    from agentd.runtime.recorder import schema_text

    for kind in ("state", "cmd", "status", "config", "truth"):
        doc = json.loads(schema_text(kind))
        assert set(doc["properties"]) == wire._KEYS[kind] == set(doc["required"]), kind


@FUZZ
@given(st.integers(1, MAX_WAYPOINTS), st.data())
def test_fuzz_path_command_round_trip(n, data):
    pts = data.draw(hnp.arrays(np.float64, (n, 3), elements=_fin))
    if data.draw(st.booleans()):
        timing = dict(speed_m_s=data.draw(st.floats(1e-9, 50.0)))
    else:
        steps = data.draw(st.lists(st.floats(1e-3, 1000.0), min_size=n, max_size=n))
        timing = dict(times_s=tuple(np.cumsum(steps).tolist()))
    hd = data.draw(st.just(()) | st.lists(st.floats(-36000.0, 36000.0), min_size=n, max_size=n).map(tuple))
    m = make_path(points_m=pts, headings_deg=hd, **{"times_s": (), "speed_m_s": 0.0, **timing})
    back = decode(encode(m), "cmd")
    assert back == m and back.points_m.shape == (n, 3)


# --------------------------------------------------------------------------- the fast paths

from agentd.bus import wire as _wire  # noqa: E402  (its internals: the fast paths against the full checks)

_ODD = st.sampled_from([float("nan"), float("inf"), -float("inf"), True, False, None, "1.0", 2**70, 2**64, -1, 0, 3,
                        1e308, -1e308, [1.0], b"x"])


def _full(d: dict, kind: str):
    """The message the full checks make of a wire map (or the WireError they raise)."""
    cls, spec = _wire._WIRE[kind]
    try:
        return cls(**{attr: d[key] for attr, key in spec})
    except WireError as e:
        return e


def _same(a, b) -> bool:
    arrays = [f for f in vars(a) if isinstance(getattr(a, f), np.ndarray)]
    return a == b and all(getattr(a, f).dtype == getattr(b, f).dtype == np.float64
                          and getattr(a, f).shape == getattr(b, f).shape
                          and not getattr(a, f).flags.writeable and not getattr(b, f).flags.writeable for f in arrays)


def _agree(d: dict, kind: str) -> None:
    fast = _wire._FAST[kind](d, d["from"])
    full = _full(d, kind)
    if fast is not None:  # the fast path never accepts what the full checks refuse, and builds the same message
        assert not isinstance(full, WireError), (d, full)
        assert _same(fast, full)


def make_truth(**kw) -> TruthMsg:
    d = dict(sender="cf1", seq=8, stamp_s=1712.5, position_m=[1.0, 2.0, 0.5], velocity_m_s=[0.1, -0.2, 0.0], yaw_rad=0.3)
    d.update(kw)
    return TruthMsg(**d)


FAST_MAKERS = {"state": make_plan, "truth": make_truth}


@FUZZ
@given(st.sampled_from(sorted(FAST_MAKERS)), st.data())
def test_the_fast_decode_never_accepts_what_the_full_checks_refuse(kind, data):
    d = raw(FAST_MAKERS[kind]())
    key = data.draw(st.sampled_from(sorted(set(d) - {"type", "v"})))  # decode checks those before any path
    if isinstance(d[key], list) and data.draw(st.booleans()):  # one number inside an array made odd
        flat = d[key] if not isinstance(d[key][0], list) else d[key][data.draw(st.integers(0, len(d[key]) - 1))]
        flat[data.draw(st.integers(0, len(flat) - 1))] = data.draw(_ODD)
    else:
        d[key] = data.draw(st.one_of(_ODD, _tree))
    _agree(d, kind)


@pytest.mark.parametrize("kind", sorted(FAST_MAKERS))
def test_the_fast_decode_builds_the_message_the_full_checks_build(kind):
    d = raw(FAST_MAKERS[kind]())
    msg = _wire._FAST[kind](d, d["from"])
    assert msg is not None and _same(msg, _full(d, kind)) and _same(decode(pack(d), kind, "cf1"), msg)
    d["seq"] = 2**63  # past the counter's range: refused by both
    assert _wire._FAST[kind](d, d["from"]) is None and reason_of(pack(d), kind) == "bad_field"


def _state_values(p, v, t, **kw):
    return dict(sender="cf1", seq=3, tick=7, stamp_s=t, position_m=np.asarray(p, float), velocity_m_s=np.asarray(v, float),
                offset_m=np.array([0.0, 1.0, 0.0]), mode="flying", controlled=True, path_seq=-1, reference_m=None,
                heading_rad=0.0) | kw


@FUZZ
@given(_vec, _vec, _fin, st.integers(1, 64), st.integers(1, 256), st.data())
def test_encode_fields_writes_the_bytes_of_encode(p, v, t, L, P, data):
    values = _state_values(p, v, t)
    assert _wire.encode_fields("state", **values) == encode(StateMsg(**values))
    rows = lambda n: data.draw(hnp.arrays(np.float64, (n, 3), elements=_fin))  # noqa: E731
    planned = values | dict(plan_u_m_s=rows(L), predicted_m=rows(P), status="solved", solve_time_s=np.float64(0.004),
                            iterations=np.int64(25), work_s=0.001, slack_max=0.0)
    assert _wire.encode_fields("state", **planned) == encode(StateMsg(**planned))
    truth = dict(sender="cf1", seq=9, stamp_s=t, position_m=np.asarray(p, float), velocity_m_s=np.asarray(v, float),
                 yaw_rad=data.draw(_fin))
    assert _wire.encode_fields("truth", **truth) == encode(TruthMsg(**truth))


@pytest.mark.parametrize("field,value,reason", [
    ("position_m", np.array([np.nan, 0.0, 0.0]), "non_finite"),
    ("velocity_m_s", np.zeros(4), "bad_field"),
    ("mode", "cruising", "bad_field"),
    ("seq", -1, "bad_field"),
    ("stamp_s", float("inf"), "non_finite"),
])
def test_encode_fields_refuses_what_the_message_refuses(field, value, reason):
    values = _state_values([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], 5.0, **{field: value})
    with pytest.raises(WireError) as e:
        _wire.encode_fields("state", **values)
    assert e.value.reason == reason and e.value.field == field


def test_a_state_places_its_agent_on_its_plan_after_its_tick():
    """StateMsg.position_at: the position at the state's own tick, the plan's predicted
    positions at steps 1..P after it, the last one past the plan's end; the vectorised
    planned_position (the replay's) gives the same, and a plan at rest holds the position."""
    pred = np.arange(60.0).reshape(20, 3)
    m = make_plan(predicted_m=pred, tick=100)
    np.testing.assert_array_equal(m.position_at(100), m.position_m)
    for k in (1, 7, 20):
        np.testing.assert_array_equal(m.position_at(100 + k), pred[k - 1])
    np.testing.assert_array_equal(m.position_at(100 + 500), pred[-1])
    steps = np.array([0, 1, 7, 20, 500])
    many = planned_position(np.tile(m.position_m, (5, 1)), np.tile(pred, (5, 1, 1)), steps)
    np.testing.assert_array_equal(many, [m.position_at(100 + k) for k in steps])
    rest = make_state(tick=3)
    np.testing.assert_array_equal(rest.position_at(40), rest.position_m)


def test_a_state_carries_its_plan_and_one_left_out_is_the_plan_at_rest():
    """Wire v4: one message per agent and tick. The plan a state carries is StateMsg.plan (a
    PlanMsg of the same sender, seq and tick, its arrays shared); a state built without a
    plan carries the plan at rest, as an anchor tells it: one zero input, its position held."""
    m = make_plan(status="kept", work_s=0.002, slack_max=0.25)
    d = raw(m)
    assert d["type"] == "state" and {"u", "pred", "st", "solve", "it", "work", "slack"} <= set(d)
    back = decode(encode(m), "state", "cf1")
    p = back.plan
    assert isinstance(p, PlanMsg) and (p.sender, p.seq, p.tick, p.stamp_s) == (m.sender, m.seq, m.tick, m.stamp_s)
    assert p.plan_u_m_s is back.plan_u_m_s and p.predicted_m is back.predicted_m
    assert (p.status, p.work_s, p.slack_max, p.iterations) == ("kept", 0.002, 0.25, 25)
    np.testing.assert_array_equal(p.plan_u_m_s, np.arange(30.0).reshape(10, 3) / 7)
    rest = make_state()
    np.testing.assert_array_equal(rest.plan_u_m_s, np.zeros((1, 3)))
    np.testing.assert_array_equal(rest.predicted_m, rest.position_m[None, :])
    assert rest.status == "uncontrolled" and rest.solve_time_s == rest.work_s == 0.0 and rest.iterations == 0
    assert decode(encode(rest), "state") == rest
    for key in ("u", "pred", "st"):  # on the wire every key is given: none stands for a default there
        assert reason_of(pack({**raw(rest), key: None})) == "bad_field", key
        short = raw(rest)
        del short[key]
        assert reason_of(pack(short)) == "missing_field", key
