"""Inputs and checks shared by the fuzz tests (``tests/test_fuzz.py``) and the fuzz report
(``tests/fuzz_report.py``), so that both feed the decoders and loaders the same things.

A :class:`Target` is a hypothesis strategy of inputs and a check. The check feeds one
input to a decoder or loader and returns ``None`` when it was accepted, or a short label
(the documented error type) when it was rejected the documented way. It raises
:class:`Unclear` when the rejection is of the documented type but does not say where the
problem is (the field, the key, the file), and lets anything else propagate: any other
exception, or an ``AssertionError`` of a broken invariant, is a crash.

Targets (:data:`TARGETS`, in report order): the wire decoder (random bytes, random
msgpack values, valid messages with one field mutated, valid round trips, keys, and the
bus callbacks that count drops), the mission and machine loaders (mutated documents
built from ``deploy/missions/formation-4-post.toml`` and ``deploy/machines/post-4/a1.toml``,
random text, overrides), the Bebop ARSDK3 codec (datagrams, commands, the handshake
reply) and MAVLink (the PX4 emulator's per-datagram handler, the mavlink driver's
receive path).
"""

from __future__ import annotations

import collections
import copy
import json
import logging
import math
import os
import re
import shutil
import struct
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

os.environ.setdefault("MAVLINK20", "1")

import msgpack  # noqa: E402
import numpy as np  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402
from pymavlink.generator.mavcrc import x25crc  # noqa: E402

from agentd.bus import wire  # noqa: E402
from agentd.bus.fleet import FleetBus  # noqa: E402
from agentd.config.machine import MachineError, known_machine_keys, load_machine, machine_to_dict  # noqa: E402
from drivers.mavlink import MavlinkDriverSettings  # noqa: E402
from agentd.config.mission import MissionError, known_keys, load_mission, mission_to_dict, parse_mission  # noqa: E402
from agentd.bus.wire import (  # noqa: E402
    COMMANDS as WIRE_COMMANDS,
    MAX_PAYLOAD_BYTES,
    MAX_PLAN_LEN,
    MAX_PREDICTED_LEN,
    MODES,
    PLAN_STATUSES,
    REASONS,
    CmdMsg,
    ConfigMsg,
    MocapMsg,
    StateMsg,
    StatusMsg,
    TruthMsg,
    WireError,
    decode,
    encode,
    is_valid_name,
    parse_agent_key,
)
from drivers import bebop_proto as bp  # noqa: E402
from drivers.mavlink import MavlinkDriver  # noqa: E402
from sim.emulators.px4 import COUNTERS as PX4_COUNTERS  # noqa: E402
from sim.emulators.px4 import EmulatorSettings, PX4Emulator  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MISSION_FILE = ROOT / "deploy" / "missions" / "formation-4-post.toml"
MACHINE_FILE = ROOT / "deploy" / "machines" / "post-4" / "a1.toml"

NAN, INF = float("nan"), float("inf")


class Unclear(AssertionError):
    """A rejection of the documented type that does not name the field, key or file."""


@dataclass(frozen=True)
class Target:
    name: str  #: shown in the report and as the test id
    strategy: st.SearchStrategy
    check: Callable[[Any, Path], str | None]  #: (input, work directory) -> None (accepted) or a label


def prepare_workdir(path: Path) -> Path:
    """A work directory laid out like ``deploy/``: the example mission under
    ``missions/``, so that the machine file's relative ``mission`` path still leads to it."""
    (path / "missions").mkdir(parents=True, exist_ok=True)
    (path / "machines" / "post-4").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(MISSION_FILE, path / "missions" / MISSION_FILE.name)
    return path


# =========================================================================== common values

_SPECIAL_FLOATS = [NAN, INF, -INF, 1e308, -1e308, 5e-324, -0.0, 0.0, 1e-300, 3.5e38, -3.5e38]
_EDGE_INTS = [0, 1, -1, 255, 256, 65535, 65536, 2**31 - 1, 2**31, 2**32, 2**53 + 1, 2**63 - 1, 2**63, 2**64 - 1, -(2**63)]
_WORDS = ["", " ", "a1", "a2", "a9", "cf1", "-a", ".a", "a b", "a\n", "é", "✈", "x" * 65, "x" * 3000, "nan", "inf",
          "-inf", "true", "0", "[]", "{}", "\0", "../x", "~", "."]


def _nan_equal(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_nan_equal(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_nan_equal(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def _short(v: Any, n: int = 300) -> str:
    try:
        s = repr(v)
    except ValueError:  # an int beyond the digit limit
        s = f"<{type(v).__name__}>"
    return s if len(s) <= n else s[: n - 20] + f"... ({len(s)} chars)"


# =========================================================================== wire

_WIRE_KINDS = tuple(wire._WIRE)
#: wire key -> dataclass field, per message type (the header included)
_ATTR = {kind: {key: attr for attr, key in spec} | {"type": "type"} for kind, (_cls, spec) in wire._WIRE.items()}
_ALL_WIRE_KEYS = sorted({k for m in _ATTR.values() for k in m})
_ARRAY_KEYS = {"p", "vel", "off", "u", "pred", "ref", "pts"}  #: (3,) or (L, 3) arrays ("pts" empty but for goto/path)
_MAP_KEYS = {"offs", "links", "drops", "mission"}

_ids = st.sampled_from(["cf1", "a1", "a2", "ground", "drone_7", "A.b-c_9"]) | st.from_regex(
    r"\A[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}\Z")
_u63 = st.integers(0, 2**63 - 1) | st.sampled_from([0, 1, 2**63 - 1])
_fin = st.floats(allow_nan=False, allow_infinity=False)
_nonneg = st.floats(min_value=0.0, allow_nan=False, allow_infinity=False)
_vec3 = st.lists(_fin, min_size=3, max_size=3) | st.tuples(st.integers(-(2**53), 2**53), _fin, _fin)


def _rows(max_rows: int) -> st.SearchStrategy:
    return hnp.arrays(np.float64, st.integers(1, max_rows).map(lambda n: (n, 3)), elements=_fin)


_json_leaf = (st.none() | st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats(allow_nan=False)
              | st.text(max_size=10))
_json = st.recursive(_json_leaf, lambda ch: st.lists(ch, max_size=4) | st.dictionaries(st.text(max_size=8), ch, max_size=4),
                     max_leaves=12)


def _mission_dict() -> dict:
    return mission_to_dict(load_mission(MISSION_FILE))


_MISSION_DICT = _mission_dict()

_path_seqs = st.sampled_from([-1, 0, 1, 2**62 - 1]) | _u63
_reasons = st.sampled_from(["", "a2: 0.83 m behind its moving slot for 1.0 s (blocked?)", "x" * wire.MAX_REASON_LEN, "é ✈"]) | \
    st.text(alphabet=st.characters(categories=("L", "N", "P", "Zs")), max_size=40).filter(str.isprintable)


@st.composite
def _path_cmds(draw) -> CmdMsg:
    """A valid "goto" or "path": waypoints with a speed or increasing times, headings or none."""
    c = draw(st.sampled_from(wire.PATH_COMMANDS))
    n = 1 if c == "goto" else draw(st.integers(1, wire.MAX_WAYPOINTS))
    pts = draw(hnp.arrays(np.float64, (n, 3), elements=_fin))
    if draw(st.booleans()):
        speed, times = draw(st.floats(1e-6, wire.MAX_SPEED_M_S)), ()
    else:
        steps = draw(st.lists(st.floats(1e-3, 100.0), min_size=n, max_size=n))
        speed, times = 0.0, tuple(np.cumsum(steps).tolist())
    hd = draw(st.just(()) | st.lists(st.floats(-720.0, 720.0), min_size=n, max_size=n).map(tuple))
    return CmdMsg(sender=draw(_ids), seq=draw(_u63), stamp_s=draw(_fin), command=c, points_m=pts, speed_m_s=speed,
                  times_s=times, headings_deg=hd)


wire_messages = st.one_of(
    st.builds(StateMsg, sender=_ids, seq=_u63, tick=_u63, stamp_s=_fin, position_m=_vec3, velocity_m_s=_vec3,
              offset_m=_vec3, mode=st.sampled_from(MODES), controlled=st.booleans(), path_seq=_path_seqs,
              reference_m=_vec3, heading_rad=_fin, plan_u_m_s=_rows(MAX_PLAN_LEN),
              predicted_m=_rows(MAX_PREDICTED_LEN), status=st.sampled_from(PLAN_STATUSES),
              solve_time_s=_nonneg, iterations=_u63),
    st.builds(CmdMsg, sender=_ids, seq=_u63, stamp_s=_fin, command=st.just("formation"),
              offsets=st.dictionaries(_ids, _vec3, min_size=1, max_size=12)),
    st.builds(CmdMsg, sender=_ids, seq=_u63, stamp_s=_fin, command=st.sampled_from([c for c in WIRE_COMMANDS if c not in ("formation", *wire.PATH_COMMANDS)]),
              offsets=st.just({})),
    st.builds(CmdMsg, sender=_ids, seq=_u63, stamp_s=_fin, command=st.sampled_from(["hold", "land"]), reason=_reasons),
    _path_cmds(),
    st.builds(StatusMsg, sender=_ids, seq=_u63, stamp_s=_fin, mode=st.sampled_from(MODES), driver=_ids,
              driver_healthy=st.booleans(), ticks=_u63, deadline_misses=_u63, fallbacks=_u63, lag99_s=_nonneg,
              age50_s=_nonneg, age99_s=_nonneg, links=st.dictionaries(_ids, st.tuples(_u63, _u63, _u63), max_size=8),
              drops=st.dictionaries(st.sampled_from(REASONS + ("old_tick", "bad_key", "own_id")), _u63, max_size=6),
              alive=st.lists(_ids, max_size=8).map(tuple)),
    st.builds(ConfigMsg, sender=_ids, seq=_u63, stamp_s=_fin, driver=_ids,
              mission=st.just(_MISSION_DICT) | st.dictionaries(st.text(max_size=8), _json, min_size=1, max_size=5)),
    st.builds(MocapMsg, sender=_ids, seq=_u63, stamp_s=_fin, position_m=_vec3, yaw_rad=_fin),
    st.builds(TruthMsg, sender=_ids, seq=_u63, stamp_s=_fin, position_m=_vec3, velocity_m_s=_vec3, yaw_rad=_fin),
)

_mp_leaf = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.sampled_from(_EDGE_INTS) | st.floats()
            | st.sampled_from(_SPECIAL_FLOATS) | st.text(max_size=12) | st.sampled_from(_WORDS[:-3] + list(MODES))
            | st.binary(max_size=12) | st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=4)))
_mp_key = st.text(max_size=6) | st.sampled_from(_ALL_WIRE_KEYS) | st.integers(-5, 5)
msgpack_values = st.recursive(_mp_leaf, lambda ch: st.lists(ch, max_size=6) | st.dictionaries(_mp_key, ch, max_size=6),
                              max_leaves=24)
#: maps that pass the header checks, so that the field validators see the values
_message_shaped = st.builds(
    lambda kind, fields, extra: {"type": kind, "v": wire.SCHEMA_VERSION, **fields, **extra},
    st.sampled_from(_WIRE_KINDS),
    st.fixed_dictionaries({}, optional={k: msgpack_values for k in _ALL_WIRE_KEYS if k not in ("type", "v")}),
    st.dictionaries(_mp_key, msgpack_values, max_size=2),
)


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _tokens(text: str) -> set[str]:
    return set(re.split(r"[\s,:;()'\"\[\]]+", text))


def _check_wire_error(e: WireError, payload: bytes, kind: str) -> None:
    """What every WireError must be: a known reason, and a location when it is about one field."""
    if e.reason not in REASONS or not str(e).startswith(e.reason):
        raise AssertionError(f"WireError with reason {e.reason!r} not in REASONS: {e}")
    known = set(_ATTR[kind].values())
    if e.field and e.field not in known and e.field.split("[")[0] not in known:  # offsets[cf1] is a field too
        raise Unclear(f"field {e.field!r} is no field of a {kind} message: {e}")
    if e.reason in ("bad_field", "non_finite", "bad_version", "wrong_type", "sender_mismatch"):
        if not e.field and not e.detail.startswith("map key "):
            raise Unclear(f"{e.reason} without the field: {e}")
    elif e.reason in ("missing_field", "unknown_field"):
        if not e.detail:
            raise Unclear(f"{e.reason} without the keys: {e}")
    elif e.reason == "too_large":
        if re.match(r"\d+ exceeds", e.detail) or not e.detail:  # msgpack's own words: no location
            raise Unclear(f"too_large without the field: {e} (payload {len(payload)} bytes)")


def check_wire_bytes(payload: bytes, _wd: Path) -> str | None:
    """Any bytes, decoded as every message type: a message or a WireError."""
    accepted = False
    for kind in _WIRE_KINDS:
        try:
            msg = decode(payload, kind, "cf1")
        except WireError as e:
            _check_wire_error(e, payload, kind)
        else:
            accepted = True
            assert decode(encode(msg), kind, "cf1") == msg
    return None if accepted else "WireError"


def check_wire_value(obj: Any, wd: Path) -> str | None:
    return check_wire_bytes(_pack(obj), wd)


def _names(e: WireError, key: Any, kind: str) -> bool:
    """Whether the error points at wire key ``key`` (or at its field)."""
    if not isinstance(key, str):
        return repr(key)[:40] in e.detail
    attr = _ATTR[kind].get(key)
    if attr is not None and (e.field == attr or e.field.startswith(attr + "[")):
        return True
    toks = _tokens(e.detail)
    if key in toks or (attr is not None and (attr in toks or any(t.startswith(attr + "[") for t in toks))):
        return True
    return e.reason in ("unknown_field", "too_large") and key[:40] in e.detail


@st.composite
def wire_mutations(draw) -> tuple[str, str, dict, str, Any]:
    """(kind, sender, raw map, operation, wire key): a valid message with one thing wrong."""
    msg = draw(wire_messages)
    kind = msg.TYPE
    d = msgpack.unpackb(encode(msg), raw=False, strict_map_key=False)
    keys = sorted(_ATTR[kind])
    op = draw(st.sampled_from(["delete", "extra", "replace", "replace", "range", "element", "shape", "huge", "entry"]))
    key: Any = draw(st.sampled_from(keys))
    if op == "delete":
        del d[key]
    elif op == "extra":
        key = draw(st.text(max_size=50) | st.sampled_from(_ALL_WIRE_KEYS) | st.integers(-(2**63), 2**64 - 1))
        if key in d:
            op = "replace"
        d[key] = draw(msgpack_values)
    elif op == "replace":
        d[key] = draw(msgpack_values)
    elif op == "range":
        d[key] = draw(st.sampled_from(_EDGE_INTS + _SPECIAL_FLOATS + [-1.5, True, False, "", "x" * 300]))
    elif op in ("element", "shape") and (key not in _ARRAY_KEYS or not d[key]):
        key = draw(st.sampled_from(sorted(k for k in _ARRAY_KEYS & set(d) if d[k]) or ["t"]))
        if key == "t":
            d[key] = NAN
    if op == "element" and key in _ARRAY_KEYS:
        bad = draw(st.sampled_from([NAN, INF, -INF, None, True, "1.0", b"\x00", [1.0], {}, 2**64 - 1, -(2**63)]))
        a = d[key]
        row = draw(st.integers(0, len(a) - 1))
        if isinstance(a[row], list):
            a[row][draw(st.integers(0, len(a[row]) - 1))] = bad
        else:
            a[row] = bad
    elif op == "shape" and key in _ARRAY_KEYS:
        a = d[key]
        flat = a if not isinstance(a[0], list) else [x for r in a for x in r]
        d[key] = draw(st.sampled_from([
            [], [[]], flat[:2], flat + [0.0], [flat], [flat[:2]] * 2, [[x] for x in flat], [[[0.0, 0.0, 0.0]]],
            [flat[:3], flat[:2]], [[0.0] * 4], {"0": flat}, tuple(flat),
        ]))
    elif op == "huge":
        n = draw(st.sampled_from([4, 65, 256, 257, 1000, 2400, 5000]))
        d[key] = draw(st.sampled_from([[[0.5, 0.5, 0.5]] * n, [0.5] * n, ["a"] * n, {f"a{i}": [0.0] * 3 for i in range(n)},
                                       "x" * (n * 20)]))
    elif op == "entry":
        if not (_MAP_KEYS & set(d)):
            d["t"] = INF
            key = "t"
        else:
            key = draw(st.sampled_from(sorted(_MAP_KEYS & set(d))))
            m = d[key]
            if m and draw(st.booleans()):
                m[draw(st.sampled_from(sorted(m, key=repr)))] = draw(msgpack_values)
            else:
                m[draw(_mp_key | st.sampled_from(["-bad", "a b", "x" * 70]))] = draw(msgpack_values)
    return kind, msg.sender, d, op, key


def check_wire_mutation(case, _wd: Path) -> str | None:
    kind, sender, d, op, key = case
    payload = _pack(d)
    try:
        msg = decode(payload, kind, sender)
    except WireError as e:
        _check_wire_error(e, payload, kind)
        if len(payload) > MAX_PAYLOAD_BYTES:
            if e.reason != "too_large":
                raise AssertionError(f"a payload of {len(payload)} bytes rejected as {e}") from None
        elif not _names(e, key, kind):
            raise Unclear(f"{op} of {key!r} rejected as {str(e)[:200]!r} (field {e.field!r}): the key is not named") from None
        return "WireError"
    again = encode(msg)
    assert encode(decode(again, kind, sender)) == again, "an accepted message does not re-encode to itself"
    return None


def check_wire_round_trip(msg, _wd: Path) -> str | None:
    payload = encode(msg)
    back = decode(payload, msg.TYPE, msg.sender)
    assert back == msg, f"decode(encode(m)) != m for {msg!r}"
    assert encode(back) == payload
    return None


wire_keys = st.one_of(
    st.tuples(st.just("build"), _ids | st.text(max_size=70) | st.sampled_from(_WORDS), _ids | st.text(max_size=70),
              st.sampled_from(["state", "status", "config", "alive", "mocap"])),
    st.tuples(st.just("parse"), st.builds(lambda parts: "/".join(parts), st.lists(
        st.sampled_from(["dmpc", "agent", "mocap", "cmd", "f", "cf1", "", "*", "**", "a b", "-x", "state", "alive"])
        | _ids | st.text(max_size=6), max_size=6)) | st.text(max_size=40), st.none(), st.none()),
)
_BUILDERS = {"state": wire.state_key, "status": wire.status_key, "config": wire.config_key,
             "alive": wire.alive_key, "mocap": wire.mocap_key}


def check_wire_key(case, _wd: Path) -> str | None:
    op, a, b, kind = case
    if op == "parse":
        got = parse_agent_key(a)
        if got is None:
            return "not a key (None)"
        fleet, agent, k = got
        assert is_valid_name(fleet) and is_valid_name(agent), got
        assert _BUILDERS[k](fleet, agent) == a, (a, got)
        return None
    try:
        key = _BUILDERS[kind](a, b)
    except ValueError as e:
        if not (str(e).startswith("invalid fleet ") or str(e).startswith("invalid agent id ")):
            raise Unclear(f"key builder error does not say which name: {e}") from None
        assert not (is_valid_name(a) and is_valid_name(b))
        return "ValueError"
    assert parse_agent_key(key) == (a, b, kind), key
    return None


# --------------------------------------------------------------------------- the bus


class _Payload:
    def __init__(self, data: bytes):
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    def __init__(self, key: str, data: bytes):
        self.key_expr, self.payload = key, _Payload(data)


class _Errors(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


_BUS_REASONS = set(REASONS) | {"bad_key", "own_id", "unknown_sender", "old_tick"}
bus_samples = st.tuples(
    st.sampled_from(["state", "cmd"]),
    st.sampled_from(["cf1", "cf2", "me", "stranger", "bad id", ""]),
    wire_mutations() | wire_messages.map(lambda m: (m.TYPE, m.sender, msgpack.unpackb(encode(m), raw=False), "valid", ""))
    | st.binary(max_size=200),
)


def check_bus_sample(case, _wd: Path) -> str | None:
    """A sample through the daemon's Zenoh callbacks: kept, or dropped and counted once."""
    kind, key_id, body = case
    payload = body if isinstance(body, bytes) else _pack(body[2])
    if kind == "cmd":
        name = body[2].get("cmd") if not isinstance(body, bytes) and isinstance(body[2].get("cmd"), str) else "hold"
        key = f"dmpc/f/cmd/{name}"
    else:
        key = f"dmpc/f/agent/{key_id}/{kind}"
    bus = FleetBus(None, "f", "me", ["cf1", "cf2"])
    errors = _Errors()
    log = logging.getLogger("agentd.bus")
    log.addHandler(errors)
    try:
        {"state": bus._on_state, "cmd": bus._on_cmd}[kind](_Sample(key, payload))
    finally:
        log.removeHandler(errors)
    if errors.records:
        rec = errors.records[0]
        raise AssertionError(f"the bus callback failed: {rec.getMessage()} {rec.exc_info[1]!r}" if rec.exc_info else rec.getMessage())
    drops = bus.drops.snapshot()
    kept = sum(len(h.states) for h in bus.snapshot().values()) + len(bus.take_commands())
    assert drops["total"] + kept <= 1, (drops, kept)
    if kept:
        return None
    if kind == "cmd" and not drops["total"]:
        raise AssertionError("a command neither taken nor counted as a drop")
    assert drops["total"] == 1, f"a sample neither kept nor counted: {drops}"
    reason = next(iter(drops["by_reason"]))
    assert reason in _BUS_REASONS, reason
    return "dropped"


# =========================================================================== TOML documents


class RawToml(str):
    """A value written into a TOML document as is (a 5000-digit integer, deep nesting)."""


_BARE = re.compile(r"[A-Za-z0-9_-]+")


def _toml_str(s: str) -> str:
    out = []
    for ch in s:
        o = ord(ch)
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif o < 0x20 or o == 0x7F:
            out.append(f"\\u{o:04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_key(k: str) -> str:
    return k if _BARE.fullmatch(k) else _toml_str(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, RawToml):
        return str(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(c) for c in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(c)}" for k, c in v.items()) + "}"
    raise TypeError(f"no TOML for {type(v).__name__}")


def toml_dumps(doc: dict) -> str:
    """TOML text of a document: tables as ``[headers]``, arrays of tables as ``[[headers]]``,
    scalars and inline values before sub-tables. ``tomllib.loads`` gives the document back."""
    lines: list[str] = []

    def aot(v: Any) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)

    def table(path: tuple[str, ...], t: dict, header: str) -> None:
        if header:
            lines.append(header)
        subs = []
        for k, v in t.items():
            if isinstance(v, dict) or aot(v):
                subs.append((k, v))
            else:
                lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in subs:
            p = (*path, k)
            name = ".".join(_toml_key(x) for x in p)
            if isinstance(v, dict):
                table(p, v, f"[{name}]")
            else:
                for item in v:
                    table(p, item, f"[[{name}]]")

    table((), doc, "")
    return "\n".join(lines) + "\n"


def _has_raw(v: Any) -> bool:
    if isinstance(v, RawToml):
        return True
    if isinstance(v, dict):
        return any(_has_raw(c) for c in v.values())
    if isinstance(v, list):
        return any(_has_raw(c) for c in v)
    return False


def _deep(n: int) -> RawToml:
    return RawToml("[" * n + "1" + "]" * n)


_toml_scalar = st.one_of(
    st.booleans(), st.integers(), st.integers(-3, 20), st.sampled_from([v for v in _EDGE_INTS] + [10**30, -(10**30)]),
    st.floats(), st.sampled_from(_SPECIAL_FLOATS), st.floats(-3, 3), st.text(max_size=8), st.sampled_from(_WORDS),
    st.sampled_from([RawToml("9" * 5000), RawToml("-" + "1" * 4400), RawToml("0x" + "f" * 4000), _deep(40), _deep(400),
                     _deep(3000), RawToml("{" + "a = {" * 300 + "}" * 301)]),
)
toml_values = st.recursive(_toml_scalar, lambda ch: st.lists(ch, max_size=4) | st.dictionaries(st.text(max_size=6), ch, max_size=3),
                           max_leaves=8)


def _paths(node: Any, prefix: tuple = ()):
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        yield (*prefix, k)
        yield from _paths(v, (*prefix, k))


def _get(node: Any, path: tuple) -> Any:
    for k in path:
        node = node[k]
    return node


def location(path: tuple, empty: str = "") -> str:
    """The dotted form the loaders use: ``agents[2].start``, ``driver.kinematic.tau_s``
    (an empty key written as ``empty``)."""
    out = ""
    for i, p in enumerate(path):
        out += f"[{p}]" if isinstance(p, int) else (f".{p or empty}" if i else str(p or empty))
    return out


def _top(loc: str) -> str:
    return re.split(r"[.\[]", loc, maxsplit=1)[0]


def mutated_documents(base: dict, new_keys: list[str]) -> st.SearchStrategy:
    """Documents made from ``base``: keys deleted or renamed, values replaced (other types,
    NaN, huge, negative, empty), unknown keys added, tables turned into arrays and back.
    Yields (document, locations of the changes)."""

    @st.composite
    def build(draw):
        d = copy.deepcopy(base)
        changed: list[str] = []
        for _ in range(draw(st.sampled_from([1, 1, 1, 2, 3]))):
            paths = list(_paths(d))
            if not paths:
                break
            path = draw(st.sampled_from(paths))
            parent, key = _get(d, path[:-1]), path[-1]
            target = parent[key]
            op = draw(st.sampled_from(["delete", "rename", "replace", "replace", "number", "add", "shape"]))
            if op == "delete":
                del parent[key]
            elif op == "rename" and isinstance(key, str):
                new = draw(st.sampled_from([key.upper(), key.lower(), key + "s", key[:-1], " " + key, key.replace("_", "-")])
                           | st.sampled_from(new_keys) | st.text(max_size=8))
                if new in parent:
                    continue
                parent[new] = parent.pop(key)
                path = (*path[:-1], new)
            elif op == "number" and isinstance(target, (int, float)) and not isinstance(target, bool):
                parent[key] = draw(st.sampled_from([-target, 0, 0.0, -1, target * 10**6, target + 0.5, float(target),
                                                    NAN, INF, -INF, 10**19, -(10**19), 10**400]))
                if isinstance(parent[key], int) and abs(parent[key]) > 10**300:
                    parent[key] = RawToml(str(parent[key])[:5000])  # 401 digits: beyond any float
            elif op == "add" and isinstance(target, dict):
                new = draw(st.sampled_from(new_keys) | st.text(max_size=8))
                if new in target:
                    continue
                target[new] = draw(toml_values)
                path = (*path, new)
            elif op == "shape":
                if isinstance(target, dict):
                    parent[key] = draw(st.sampled_from([[target], [target, target], list(target.values()), [], [[target]]]))
                elif isinstance(target, list):
                    parent[key] = draw(st.sampled_from([target[0] if target and isinstance(target[0], dict) else {"0": target},
                                                        {}, target * 3, target[:1], [target]]))
                else:
                    parent[key] = draw(st.sampled_from([[target], {"value": target}, [[target]], {}]))
            else:
                parent[key] = draw(toml_values)
            changed.append(location(path))
        return d, tuple(changed)

    return build()


# --------------------------------------------------------------------------- loader checks


def _schema_locations(keys: list[str]) -> set[str]:
    out = set(keys)
    for k in keys:
        for i, ch in enumerate(k):
            if ch in ".[":
                out.add(k[:i])
        out.update(k[:i + 2] for i in range(len(k)) if k.startswith("[]", i))
    return out


_MISSION_LOCATIONS = _schema_locations(known_keys())
_MACHINE_LOCATIONS = _schema_locations(known_machine_keys())


def _parse_toml(data: bytes) -> dict | None:
    try:
        return tomllib.loads(data.decode("utf-8"))
    except Exception:  # what the loader itself must turn into its error
        return None


def _check_loader_error(e, file: Path, data: bytes, schema: set[str], changed: tuple[str, ...]) -> None:
    """A MissionError / MachineError: names the file; names a key that exists (in the file
    or the schema) unless the file is no TOML document at all; for one change, the key
    is in the changed table or the message names the changed key."""
    src = str(file)
    text = str(e)
    if e.source != src or not text.startswith(src + ": "):
        raise Unclear(f"the error does not start with the file {src!r}: {text[:200]!r}")
    if not e.message:
        raise Unclear(f"an error without a message: {text!r}")
    doc = _parse_toml(data)
    if not e.key:
        if doc is not None and "nested too deeply" not in e.message:
            raise Unclear(f"a readable TOML document rejected without a key: {text[:200]!r}")
        return
    if not text.startswith(f"{src}: {e.key}: "):
        raise Unclear(f"the key is not where it should be in the text: {text[:200]!r}")
    here = {location(p, e) for p in _paths(doc) for e in ("", '""')} if doc is not None else set()
    if e.key not in here and re.sub(r"\[\d+\]", "[]", e.key) not in schema:
        raise Unclear(f"names {e.key!r}, neither a key of the file nor of the schema: {text[:200]!r}")
    if len(changed) == 1 and doc is not None:
        c = changed[0]
        if _top(e.key) != _top(c) and c not in e.message:
            raise Unclear(f"the change at {c!r} is reported at {e.key!r}: {text[:200]!r}")


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _doc_bytes(doc: dict) -> bytes:
    text = toml_dumps(doc)
    if not _has_raw(doc):
        assert _nan_equal(tomllib.loads(text), doc), "fuzzlib.toml_dumps does not round trip"  # the writer's own check
    return text.encode("utf-8")


def check_mission_file(case, wd: Path) -> str | None:
    data, changed = case
    path = _write(wd / "missions" / "fuzz.toml", data)
    try:
        m = load_mission(path)
    except MissionError as e:
        _check_loader_error(e, path, data, _MISSION_LOCATIONS, changed)
        return "MissionError"
    d = mission_to_dict(m)
    json.dumps(d, allow_nan=False)
    assert parse_mission(d, str(path)) == m, "an accepted mission does not round trip through mission_to_dict"
    return None


def check_mission_overrides(case, wd: Path) -> str | None:
    path = wd / "missions" / MISSION_FILE.name
    try:
        m = load_mission(path, case)
    except MissionError as e:
        text = str(e)
        if e.source != str(path) or not text.startswith(str(path) + ": "):
            raise Unclear(f"the error does not start with the file: {text[:200]!r}") from None
        given = {ov.partition("=")[0].strip() for ov in case}
        given |= {re.sub(r"\.(\d+)(?=\.|$)", r"[\1]", k) for k in given} | set(case)
        if e.key:
            if e.key not in given and re.sub(r"\[\d+\]", "[]", e.key) not in _MISSION_LOCATIONS:
                raise Unclear(f"names {e.key!r}, neither an override nor a mission key: {text[:200]!r}") from None
        elif not any(repr(ov) in text for ov in case):
            raise Unclear(f"an override error that names neither a key nor the override: {text[:200]!r}") from None
        return "MissionError"
    json.dumps(mission_to_dict(m), allow_nan=False)
    return None


def check_machine_file(case, wd: Path) -> str | None:
    data, changed = case
    path = _write(wd / "machines" / "post-4" / "fuzz.toml", data)
    try:
        cfg = load_machine(path)
    except MachineError as e:
        _check_loader_error(e, path, data, _MACHINE_LOCATIONS, changed)
        return "MachineError"
    except MissionError as e:  # only when "mission" leads to some other file
        if e.source == str(wd / "missions" / MISSION_FILE.name) or not str(e).startswith(e.source + ": "):
            raise AssertionError(f"a MissionError from the machine loader: {e}") from None
        return "MissionError"
    json.dumps(machine_to_dict(cfg), allow_nan=False)
    return None


def _text_files(base_text: str) -> st.SearchStrategy:
    """Random text as a file: garbage bytes, random Unicode, TOML-looking lines, and the
    example file with lines dropped, doubled, cut or spliced with junk."""
    lines = base_text.splitlines()
    words = sorted({re.split(r"[\s=]", ln.strip("[] "))[0] for ln in lines if ln and not ln.startswith("#")} - {""})
    junk = st.text(max_size=12) | st.sampled_from(["[", "]", "[[", "=", '"', "'", "{", "}", ",", "\\", "\n", "#", "\0",
                                                    "\ufeff", "\r", "1e400", "nan", "9" * 4400, "[" * 600, "é"])

    @st.composite
    def edited(draw):
        ls = list(lines)
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, max(len(ls) - 1, 0)))
            op = draw(st.sampled_from(["drop", "double", "cut", "splice", "swap"]))
            if not ls:
                break
            if op == "drop":
                del ls[i]
            elif op == "double":
                ls.insert(i, ls[i])
            elif op == "cut":
                ls[i] = ls[i][: draw(st.integers(0, len(ls[i])))]
            elif op == "splice":
                c = draw(st.integers(0, len(ls[i])))
                ls[i] = ls[i][:c] + draw(junk) + ls[i][c:]
            else:
                j = draw(st.integers(0, len(ls) - 1))
                ls[i], ls[j] = ls[j], ls[i]
        return "\n".join(ls).encode("utf-8")

    tomlish = st.lists(st.tuples(st.sampled_from(words) | st.text(max_size=5), st.sampled_from([" = ", "=", " ", ".", ""]),
                                 junk | st.sampled_from(['"a1"', "1", "1.5", "[1, 2, 3]", "true", "{}"])).map("".join)
                       | st.sampled_from(words).map(lambda w: f"[{w}]") | st.sampled_from(words).map(lambda w: f"[[{w}]]"),
                       max_size=12).map(lambda ls: "\n".join(ls).encode("utf-8"))
    return st.one_of(edited(), tomlish, st.text(max_size=300).map(lambda s: s.encode("utf-8")), st.binary(max_size=300)).map(
        lambda b: (b, ()))


_MISSION_DOC = tomllib.loads(MISSION_FILE.read_text())
_MACHINE_DOC = tomllib.loads(MACHINE_FILE.read_text())
_MISSION_NEW_KEYS = sorted({k.rsplit(".", 1)[-1] for k in known_keys()} | {k.rsplit(".", 1)[-1] for k in known_machine_keys()})

mission_documents = mutated_documents(_MISSION_DOC, _MISSION_NEW_KEYS).map(lambda dc: (_doc_bytes(dc[0]), dc[1]))
mission_texts = _text_files(MISSION_FILE.read_text())
machine_documents = mutated_documents(_MACHINE_DOC, _MISSION_NEW_KEYS).map(lambda dc: (_doc_bytes(dc[0]), dc[1]))
machine_texts = _text_files(MACHINE_FILE.read_text())

_override_keys = (st.sampled_from(known_keys()).map(lambda k: k.replace("[]", ".0"))
                  | st.sampled_from(known_keys()).map(lambda k: k.replace("[]", "[7]"))
                  | st.text(max_size=12) | st.sampled_from(["", ".", "controller.", "agents", "agents.x.id", "a..b", "mission.name.x"]))
_override_values = st.sampled_from(["0", "-1", "1.5", "true", "[1, 2]", "[1, 2, 3]", "inf", "nan", '"x"', "x", "", "{a=1}",
                                    "[[1]]", "1e400", "9" * 5000, "[" * 500, '"a b"', "a1", "per_step"]) | st.text(max_size=8)
mission_overrides = st.lists(st.tuples(_override_keys, _override_values).map("=".join) | st.text(max_size=10), min_size=1, max_size=3)


# =========================================================================== Bebop ARSDK3

_frame = st.builds(bp.Frame, st.sampled_from(sorted(bp.FRAME_TYPES)), st.integers(0, 255), st.integers(0, 255),
                   st.binary(max_size=40))


def _arg_value(typ: str) -> st.SearchStrategy:
    if typ in bp._INTS:
        _fmt, lo, hi = bp._INTS[typ]
        return st.integers(lo, hi) | st.sampled_from([lo, hi, 0])
    if typ == "float":
        return st.floats(width=32) | st.sampled_from([NAN, INF, -INF, 0.0, -0.0])
    if typ == "double":
        return st.floats() | st.sampled_from(_SPECIAL_FLOATS)
    return st.text(max_size=10).filter(lambda s: "\0" not in s)


command_payloads = st.sampled_from(sorted(bp.COMMANDS)).flatmap(
    lambda name: st.tuples(*[_arg_value(t) for _a, t in bp.COMMANDS[name][1]]).map(lambda args: bp.encode_command(name, *args)))


@st.composite
def datagrams(draw) -> Any:
    """Valid datagrams of frames (some carrying commands) mutated: sizes, types, buffer ids,
    truncation, concatenation, junk; and random bytes; and a few non-bytes objects."""
    kind = draw(st.sampled_from(["random", "mutated", "mutated", "mutated", "object"]))
    if kind == "random":
        return draw(st.binary(max_size=300))
    if kind == "object":
        return draw(st.sampled_from([None, "text", 7, 1.5, [2, 127, 1, 7, 0, 0, 0], {"a": 1}, (1, 2), object()])
                    | st.binary(max_size=40).map(bytearray) | st.binary(max_size=40).map(memoryview))
    frames = draw(st.lists(_frame | st.builds(bp.Frame, st.sampled_from([bp.DATA, bp.DATA_WITH_ACK]),
                                             st.sampled_from([bp.BUF_D2C_NAV, bp.BUF_D2C_EVENT, bp.BUF_C2D_ACK]),
                                             st.integers(0, 255), command_payloads), min_size=1, max_size=4))
    buf = bytearray(b"".join(bp.pack_frame(f) for f in frames))
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["size", "type", "buffer", "truncate", "concat", "junk", "flip"]))
        if not buf:
            break
        starts = [0]
        while starts[-1] + 7 <= len(buf):
            size = struct.unpack_from("<I", buf, starts[-1] + 3)[0]
            if size < 7 or starts[-1] + size >= len(buf):
                break
            starts.append(starts[-1] + size)
        at = draw(st.sampled_from(starts))
        if op == "size" and at + 7 <= len(buf):
            struct.pack_into("<I", buf, at + 3, draw(st.sampled_from([0, 1, 6, 7, 8, bp.MAX_FRAME_SIZE, bp.MAX_FRAME_SIZE + 1,
                                                                      2**32 - 1]) | st.integers(0, 2**32 - 1)))
        elif op == "type" and at < len(buf):
            buf[at] = draw(st.integers(0, 255))
        elif op == "buffer" and at + 1 < len(buf):
            buf[at + 1] = draw(st.integers(0, 255))
        elif op == "truncate":
            del buf[draw(st.integers(0, len(buf))):]
        elif op == "concat":
            buf += b"".join(bp.pack_frame(f) for f in draw(st.lists(_frame, min_size=1, max_size=3)))
        elif op == "junk":
            i = draw(st.integers(0, len(buf)))
            buf[i:i] = draw(st.binary(min_size=1, max_size=10))
        elif op == "flip":
            buf[draw(st.integers(0, len(buf) - 1))] ^= draw(st.integers(1, 255))
    return bytes(buf)


def check_datagram(data: Any, _wd: Path) -> str | None:
    frames, errors = bp.unpack_datagram(data)
    assert isinstance(frames, list) and isinstance(errors, list) and len(errors) <= 1, (frames, errors)
    assert all(isinstance(f, bp.Frame) for f in frames) and all(isinstance(e, str) and e for e in errors)
    if not isinstance(data, (bytes, bytearray, memoryview)):
        assert frames == [] and errors and errors[0].startswith("not bytes"), (data, frames, errors)
        return "error reported"
    buf = bytes(data)
    packed = b"".join(bp.pack_frame(f) for f in frames)
    assert buf.startswith(packed), "the frames are not the start of the datagram"
    if not errors:
        assert packed == buf and buf, "a datagram not covered by its frames without an error"
        return None
    m = re.search(r"at offset (\d+)", errors[0])
    if m:
        assert int(m.group(1)) == len(packed), (errors, len(packed))
    elif not (buf == b"" and errors == ["empty datagram"]):
        raise Unclear(f"an error that does not say where: {errors[0]!r}")
    return "error reported"


command_inputs = st.one_of(
    st.binary(max_size=64),
    st.tuples(command_payloads, st.sampled_from(["cut", "extend", "ids", "flip"]), st.integers(0, 2**16), st.binary(min_size=1, max_size=8))
    .map(lambda c: _mutate_command(*c)),
)


def _mutate_command(p: bytes, op: str, n: int, junk: bytes) -> bytes:
    b = bytearray(p)
    if op == "cut":
        del b[n % (len(b) + 1):]
    elif op == "extend":
        b += junk
    elif op == "ids":
        b[n % 4] = junk[0]
    elif b:
        b[n % len(b)] ^= junk[0] or 1
    return bytes(b)


def check_command(payload: bytes, _wd: Path) -> str | None:
    try:
        name, args = bp.decode_command(payload)
    except bp.ProtoError as e:
        msg = str(e)
        assert msg == e.reason and msg
        if len(payload) < 4:
            ok = msg.startswith("truncated command header")
        else:
            ids = struct.unpack_from("<BBH", payload)
            known = bp._BY_ID.get(ids)
            if known is None:
                ok = msg == "unknown command {},{},{}".format(*ids)
            else:
                argnames = [a for a, _t in bp.COMMANDS[known][1]]
                ok = msg.startswith(known + ": ") and ("trailing" in msg or any(repr(a) in msg for a in argnames))
        if not ok:
            raise Unclear(f"{msg!r} does not name the command and argument of {payload[:8].hex()}") from None
        return "ProtoError"
    spec = bp.COMMANDS[name][1]
    assert list(args) == [a for a, _t in spec], (name, args)
    if not any(isinstance(v, float) and math.isnan(v) for v in args.values()):
        assert bp.encode_command(name, *args.values()) == payload, "decode then encode changed the bytes"
    return None


_json_doc = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8) | st.sampled_from(_EDGE_INTS),
    lambda ch: st.lists(ch, max_size=4) | st.dictionaries(st.text(max_size=8) | st.sampled_from(["status", "c2d_port"]), ch, max_size=4),
    max_leaves=10)
_reply_objects = st.fixed_dictionaries({}, optional={
    "status": st.sampled_from([0, 0, 0, -4000, -3999, -3998, -3997, 1, "0", 0.0, None, True, [0]]) | st.integers(),
    "c2d_port": st.sampled_from([54321, 1, 65535, 0, 65536, -1, "54321", 5.0, None, True, [1]]) | st.integers(),
    "arstream_fragment_size": st.integers(), "x": _json_doc,
})
handshake_inputs = st.one_of(
    st.binary(max_size=200),
    st.text(max_size=100).map(lambda s: s.encode("utf-8")),
    _json_doc.map(lambda v: json.dumps(v).encode()),
    st.tuples(_reply_objects, st.sampled_from([b"", b"\0", b"\0\0", b" \n", b"\r\n\0", b"x", b"}"])).map(
        lambda t: json.dumps(t[0]).encode() + t[1]),
    st.sampled_from([b"[" * 100_000, b"{\"a\":" * 50_000, b"\xff\xfe", b"", b"null", b"1e999", b"9" * 5000,
                     b'{"status": 0, "c2d_port": 1e999}', b'{"status": ' + b"9" * 5000 + b"}"]),
)


def check_handshake(data: bytes, _wd: Path) -> str | None:
    try:
        reply = bp.parse_handshake_reply(data)
    except bp.ProtoError as e:
        msg = str(e)
        if not msg.startswith("handshake"):
            raise Unclear(f"{msg!r} does not say it is the handshake") from None
        try:
            doc = json.loads(data.rstrip(b"\0 \t\r\n").decode("utf-8"))
        except Exception:
            doc = None
        if isinstance(doc, dict):
            status = doc.get("status")
            want = "status" if not (isinstance(status, int) and not isinstance(status, bool) and status == 0) else "c2d_port"
            if want not in msg:
                raise Unclear(f"{msg!r} does not name {want!r} of {doc!r}") from None
        return "ProtoError"
    assert isinstance(reply, dict) and reply["status"] == 0 and 1 <= reply["c2d_port"] <= 65535
    return None


# =========================================================================== MAVLink


_HANDLED = [mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_COMMAND_LONG, mav.MAVLINK_MSG_ID_COMMAND_INT,
            mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mav.MAVLINK_MSG_ID_COMMAND_ACK,
            mav.MAVLINK_MSG_ID_STATUSTEXT, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
            mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ, mav.MAVLINK_MSG_ID_PARAM_SET]
_ALL_IDS = sorted(mav.mavlink_map)
_COMMANDS = [mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_CMD_NAV_LAND,
             mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mav.MAV_CMD_SET_MESSAGE_INTERVAL]
_F32 = [NAN, INF, -INF, 0.0, -0.0, 1.0, 0.5, 6.0, 21196.0, 3.4e38, -3.4e38, 1e-45, 2.0**31, 1479.0]
_INT_RANGES = {"B": (0, 255), "b": (-128, 127), "H": (0, 65535), "h": (-32768, 32767), "I": (0, 2**32 - 1),
               "i": (-(2**31), 2**31 - 1), "Q": (0, 2**64 - 1), "q": (-(2**63), 2**63 - 1)}
_FIELD_VALUES = {
    "command": st.sampled_from(_COMMANDS) | st.integers(0, 65535),
    "target_system": st.sampled_from([0, 1, 1, 2, 255]), "target_component": st.sampled_from([0, 1, 1, 190, 255]),
    "type_mask": st.sampled_from([1479, 2503, 3527, 3576, 0, 0xFFFF, 1479 | 0x1000]) | st.integers(0, 65535),
    "coordinate_frame": st.sampled_from([mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_NED, 0, 7, 255]),
    "frame": st.sampled_from([mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_NED, 0, 6, 255]),
    "autopilot": st.sampled_from([mav.MAV_AUTOPILOT_PX4, mav.MAV_AUTOPILOT_INVALID, 3, 255]),
    "custom_mode": st.sampled_from([(4 << 16) | (3 << 24), 6 << 16, 0, 2**32 - 1]) | st.integers(0, 2**32 - 1),
    "param_type": st.sampled_from([mav.MAV_PARAM_TYPE_REAL32, mav.MAV_PARAM_TYPE_INT32, 0, 255]),
    "param_index": st.sampled_from([-1, -1, 0, 9, 10, -32768]) | st.integers(-32768, 65535),
}
#: names the PX4 emulator serves (and QGroundControl's _HASH_CHECK, which it does not)
_PARAM_IDS = [b"COM_OF_LOSS_T", b"MC_YAWRATE_MAX", b"MIS_TAKEOFF_ALT", b"MPC_Z_VEL_MAX_DN", b"MAV_SYS_ID",
              b"SYS_AUTOSTART", b"_HASH_CHECK"]


def _field_strategy(name: str, code: str, count: int) -> st.SearchStrategy:
    if name == "param_id":
        return st.sampled_from(_PARAM_IDS) | st.binary(max_size=count or 1)
    if code in ("s", "c"):
        return st.binary(max_size=count or 1)
    if name in _FIELD_VALUES and count <= 1 and code in _INT_RANGES:
        lo, hi = _INT_RANGES[code]
        return _FIELD_VALUES[name].map(lambda v: min(max(v, lo), hi))  # the same name is a u8 in some messages
    if code == "f":
        one = st.sampled_from(_F32) | st.floats(width=32)
    elif code == "d":
        one = st.sampled_from(_SPECIAL_FLOATS) | st.floats()
    else:
        lo, hi = _INT_RANGES[code]
        one = st.sampled_from([lo, hi, 0, 1]) | st.integers(lo, hi)
    return st.lists(one, min_size=count, max_size=count) if count > 1 else one


def _payload_strategy(msgid: int) -> st.SearchStrategy:
    cls = mav.mavlink_map[msgid]
    fmt = cls.unpacker.format
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    tokens = re.findall(r"(\d*)([a-zA-Z?])", fmt.lstrip("<"))
    parts = [_field_strategy(n, code, int(cnt or 1) if code not in ("s", "c") else int(cnt or 1))
             for n, (cnt, code) in zip(cls.ordered_fieldnames, tokens)]

    def pack(values):
        flat: list[Any] = []
        for v in values:
            flat.extend(v if isinstance(v, list) else [v])
        return struct.pack(fmt, *flat)

    return st.tuples(*parts).map(pack)


def mav_frame(msgid: int, payload: bytes, *, seq: int = 0, sysid: int = 1, compid: int = 1, incompat: int = 0,
              compat: int = 0, crc: str = "good", trim: bool = True) -> bytes:
    """A MAVLink 2 frame around any payload; ``crc`` "good" (with the message's CRC extra),
    "extra" (a wrong CRC extra) or "bad"."""
    if trim:
        payload = payload.rstrip(b"\0") or payload[:1]
    payload = payload[:255]
    head = struct.pack("<BBBBBBBHB", 0xFD, len(payload), incompat, compat, seq, sysid, compid, msgid & 0xFFFF, msgid >> 16)
    cls = mav.mavlink_map.get(msgid)
    extra = cls.crc_extra if cls is not None else 0
    c = x25crc(head[1:] + payload)
    c.accumulate(struct.pack("B", extra if crc == "good" else (extra + 1) & 0xFF))
    value = c.crc if crc != "bad" else (c.crc ^ 0x5A5A)
    out = head + payload + struct.pack("<H", value)
    if incompat & 1:
        out += bytes(13)  # a signature block nobody checks
    return out


@st.composite
def mavlink_datagrams(draw) -> bytes:
    kind = draw(st.sampled_from(["random", "frames", "frames", "frames", "magic"]))
    if kind == "random":
        return draw(st.binary(max_size=300))
    if kind == "magic":
        return b"\xfd" + draw(st.binary(max_size=60))
    out = bytearray()
    for _ in range(draw(st.integers(1, 3))):
        msgid = draw(st.sampled_from(_HANDLED) | st.sampled_from(_ALL_IDS) | st.integers(0, 2**24 - 1))
        if msgid in mav.mavlink_map and draw(st.integers(0, 3)):
            payload = draw(_payload_strategy(msgid))
        else:
            payload = draw(st.binary(max_size=255))
        cut = draw(st.sampled_from([None, None, None, 0, 1, 5]) | st.integers(0, 255))
        if cut is not None:
            payload = payload[:cut]
        out += mav_frame(msgid, payload, seq=draw(st.integers(0, 255)), sysid=draw(st.sampled_from([1, 1, 0, 2, 191, 255])),
                         compid=draw(st.sampled_from([1, 1, 0, 190, 255])),
                         incompat=draw(st.sampled_from([0, 0, 0, 1, 2, 255])), compat=draw(st.sampled_from([0, 0, 1, 255])),
                         crc=draw(st.sampled_from(["good", "good", "good", "extra", "bad"])), trim=draw(st.booleans()))
    for _ in range(draw(st.integers(0, 2))):
        op = draw(st.sampled_from(["truncate", "flip", "junk", "len"]))
        if not out:
            break
        if op == "truncate":
            del out[draw(st.integers(0, len(out))):]
        elif op == "flip":
            out[draw(st.integers(0, len(out) - 1))] ^= draw(st.integers(1, 255))
        elif op == "junk":
            i = draw(st.integers(0, len(out)))
            out[i:i] = draw(st.binary(min_size=1, max_size=12))
        elif len(out) > 1:
            out[1] = draw(st.integers(0, 255))
    return bytes(out)


_EMULATORS: dict[int, PX4Emulator] = {}


def _emulator() -> PX4Emulator:
    """One emulator, never started: no socket, no threads; its replies go nowhere."""
    emu = _EMULATORS.get(0)
    if emu is None:
        emu = _EMULATORS[0] = PX4Emulator(EmulatorSettings())
        handled: list = []
        inner = emu._on_message

        def on_message(m, now):
            handled.append(m.get_type())
            return inner(m, now)

        emu._on_message, emu.handled = on_message, handled  # type: ignore[attr-defined]
    return emu


_GARBAGE = ("bad_frames", "unknown_messages")


def check_px4_datagram(data: bytes, _wd: Path) -> str | None:
    """One datagram into the emulator's receive handler: handled, or counted as garbage."""
    emu = _emulator()
    before = dict(emu._counters)
    emu.handled.clear()
    emu._on_datagram(data, 1000.0)
    after = dict(emu._counters)
    delta = {k: after[k] - before[k] for k in PX4_COUNTERS}
    assert delta["datagrams"] == 1, delta
    garbage = sum(delta[k] for k in _GARBAGE)
    if data and not emu.handled and not garbage:
        raise AssertionError(f"a datagram neither handled nor counted as garbage: {delta}")
    with emu._lock:
        assert np.all(np.isfinite(emu._target_enu_m)) and np.all(np.isfinite(emu._sp_vel_ned_m_s)), "non-finite state"
    return None if emu.handled and not garbage else "counted as garbage"


class _Link:
    """The mavlink driver's receive path without a network: a pymavlink ``udpin`` link
    whose socket reads are replaced by a queue of datagrams, and a driver (never started)
    whose message handler gets what pymavlink's ``recv_match`` returns, as in its rx thread."""

    def __init__(self) -> None:
        self.queue: collections.deque[bytes] = collections.deque()
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=191)
        self.conn.recv = lambda n=None: self.queue.popleft() if self.queue else b""
        self.driver = MavlinkDriver(MavlinkDriverSettings(), [0.0, 0.0, 0.0])
        self.driver._conn = self.conn

    def feed(self, data: bytes) -> list[str]:
        """Deliver one datagram; the types the driver handled."""
        self.queue.append(data)
        got = []
        for _ in range(64):  # the rx loop: recv_match until nothing is left
            try:
                msg = self.conn.recv_match(blocking=False)
            except Exception:  # pymavlink raises on some input; the driver counts it as bad
                self.driver.counters["bad"] += 1
                continue
            if msg is None:
                break
            self.driver._handle(msg)  # must not raise: its rx loop would only log it
            got.append(msg.get_type())
        return got


_LINKS: dict[int, _Link] = {}
_HEARTBEAT = mav.MAVLink(None, 1, 1).heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, 0).pack(
    mav.MAVLink(None, 1, 1))
RESYNC_DATAGRAMS = 16  #: a heartbeat gets through within this many datagrams after garbage


def check_driver_datagram(data: bytes, _wd: Path) -> str | None:
    link = _LINKS.get(0) or _LINKS.setdefault(0, _Link())
    c0 = dict(link.driver.counters)
    got = link.feed(data)
    c1 = dict(link.driver.counters)
    counted = sum(c1[k] - c0[k] for k in ("rx", "foreign", "bad"))
    assert counted >= len(got), (c0, c1, got)
    for i in range(RESYNC_DATAGRAMS):  # the parser must not stay out of step with the frames
        hb0 = link.driver.counters["rx"]
        if "HEARTBEAT" in link.feed(_HEARTBEAT) and link.driver.counters["rx"] > hb0:
            break
    else:
        raise AssertionError(f"no heartbeat got through in {RESYNC_DATAGRAMS} datagrams after {data[:40].hex()}")
    return None if got and c1["bad"] == c0["bad"] and "BAD_DATA" not in got else "counted as bad/foreign"


def close() -> None:
    for link in _LINKS.values():
        link.conn.close()
    _LINKS.clear()
    _EMULATORS.clear()


# =========================================================================== targets

TARGETS: tuple[Target, ...] = (
    Target("wire: random bytes", st.binary(max_size=400), check_wire_bytes),
    Target("wire: random msgpack values", msgpack_values | _message_shaped, check_wire_value),
    Target("wire: one field mutated", wire_mutations(), check_wire_mutation),
    Target("wire: valid round trips", wire_messages, check_wire_round_trip),
    Target("wire: key expressions", wire_keys, check_wire_key),
    Target("bus: samples into the callbacks", bus_samples, check_bus_sample),
    Target("mission: mutated documents", mission_documents, check_mission_file),
    Target("mission: random text", mission_texts, check_mission_file),
    Target("mission: overrides", mission_overrides, check_mission_overrides),
    Target("machine: mutated documents", machine_documents, check_machine_file),
    Target("machine: random text", machine_texts, check_machine_file),
    Target("bebop: datagrams", datagrams(), check_datagram),
    Target("bebop: command payloads", command_inputs, check_command),
    Target("bebop: handshake replies", handshake_inputs, check_handshake),
    Target("px4 emulator: datagrams", mavlink_datagrams(), check_px4_datagram),
    Target("mavlink driver: datagrams", mavlink_datagrams(), check_driver_datagram),
)

