"""Wire format of the agent daemons: Zenoh key expressions and versioned msgpack messages.

No I/O here: only key builders/parsers, message dataclasses, ``encode``/``decode`` and a
drop counter. Everything is world ENU, SI units (the unit is in each field name).

A payload is a msgpack map with short string keys::

    state: {"type": "state", "v", "from", "seq", "tick", "t", "p", "vel", "off", "mode", "ctl",
            "pseq", "ref", "hdg", "u", "pred", "st", "solve", "it", "work", "slack"}
    cmd:   {"type": "cmd",   "v", "from", "seq", "t", "cmd", "offs", "pts", "speed", "times", "hdgs", "why"}
    status: {"type": "status", "v", "from", "seq", "t", "mode", "drv", "drv_ok", "ticks",
             "miss", "fb", "lag99", "age50", "age99", "links", "drops", "alive"}
    config: {"type": "config", "v", "from", "seq", "t", "drv", "mission"}
    mocap: {"type": "mocap", "v", "from", "seq", "t", "p", "yaw"}
    truth: {"type": "truth", "v", "from", "seq", "t", "p", "vel", "yaw"}

A state carries the plan made with it (``u`` to ``slack``): one message per agent and
tick, as a neighbour needs them together (version 3 and older sent the plan apart, on
``dmpc/<fleet>/agent/<id>/plan``; a receiver's cost is mostly per message).
:class:`PlanMsg` is that plan as an object of its own (:attr:`StateMsg.plan`).

Arrays are nested lists of floats. Every key of a message type is required, also those a
command does not use (they are then empty or zero), and no other key is accepted. A change
of the keys or of their meaning is a new :data:`SCHEMA_VERSION`: a daemon drops every
message of another version, so a fleet (and a recording) speaks one. ``decode`` validates strictly and raises
:class:`WireError` with a short ``reason`` (see :data:`REASONS`); a receiver drops the
message and counts it in a :class:`DropCounter`. Nothing else ever escapes ``decode``.
"""

from __future__ import annotations

import copy
import itertools
import math
import threading
import types
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import msgpack
import numpy as np

from agentd.control.types import SolveStatus
from agentd.config.mission import is_valid_name

__all__ = [
    "COMMANDS",
    "FLIGHT_MODES",
    "MAX_AGENTS",
    "MAX_PAYLOAD_BYTES",
    "MAX_PLAN_LEN",
    "MAX_PREDICTED_LEN",
    "MAX_REASON_LEN",
    "MAX_WAYPOINTS",
    "MODES",
    "PATH_COMMANDS",
    "PLAN_STATUSES",
    "REASONS",
    "SCHEMA_VERSION",
    "CmdMsg",
    "ConfigMsg",
    "MocapMsg",
    "DropCounter",
    "PlanMsg",
    "StateMsg",
    "StatusMsg",
    "TruthMsg",
    "WireError",
    "alive_key",
    "cmd_key",
    "config_key",
    "decode",
    "encode",
    "encode_fields",
    "is_valid_name",
    "mocap_key",
    "parse_agent_key",
    "path_seq_of",
    "planned_position",
    "state_key",
    "status_key",
    "truth_key",
]

#: 2: a plan carries its tick's work and the largest slack it used (``work``, ``slack``);
#: 3: a state carries the formation path in force (``pseq``, ``ref``, ``hdg``), a command the
#: "goto" and "path" commands' waypoints and timing (``pts``, ``speed``, ``times``, ``hdgs``)
#: and a reason (``why``); 4: a state carries its plan (``u``, ``pred``, ``st``, ``solve``,
#: ``it``, ``work``, ``slack``), and there is no plan message on the wire any more
SCHEMA_VERSION = 4
MAX_PAYLOAD_BYTES = 64 * 1024
MAX_PLAN_LEN = 64  #: rows of StateMsg.plan_u_m_s (Hu)
MAX_PREDICTED_LEN = 256  #: rows of StateMsg.predicted_m (Hp)
MAX_AGENTS = 256  #: entries of CmdMsg.offsets
MAX_WAYPOINTS = 64  #: rows of CmdMsg.points_m (and entries of its times_s, headings_deg)
MAX_REASON_LEN = 400  #: characters of CmdMsg.reason
MAX_TIME_S = 86400.0  #: CmdMsg.times_s: a waypoint at most a day after the command
MAX_SPEED_M_S = 50.0  #: CmdMsg.speed_m_s (what any vehicle link of the project accepts)
_MAX_INT = 2**63 - 1

MODES = ("idle", "flying", "hold", "land", "fallback")
#: the modes of a daemon in flight under the fleet's control: a daemon starts idle and flies
#: from the fleet's start command on, until it is stopped or told to land. The flight that
#: `agentd launch` and the replay report judge runs from the first state message of a mission
#: agent in one of these modes to the last one.
FLIGHT_MODES = ("flying", "hold", "fallback")
COMMANDS = ("start", "hold", "land", "formation", "goto", "path")
#: the commands that give the formation a new path (CmdMsg.points_m and its timing)
PATH_COMMANDS = ("goto", "path")
#: a plan's status: the controller's ("kept": no plan made for that grid time, the plan in
#: force flies on, its inputs from that tick on; agentd/runtime/daemon.py)
PLAN_STATUSES = tuple(s.value for s in SolveStatus)

#: Every ``WireError.reason`` decode can produce.
REASONS = (
    "not_msgpack",  # not bytes, not valid msgpack, trailing data, too deeply nested
    "not_a_map",  # the top level is not a map
    "bad_version",  # "v" missing, not an int or not SCHEMA_VERSION
    "wrong_type",  # "type" is not the expected message type
    "missing_field",
    "unknown_field",
    "bad_field",  # wrong type, shape, range or enum value
    "non_finite",  # NaN or inf
    "too_large",  # payload over MAX_PAYLOAD_BYTES, or an array/map over its limit
    "sender_mismatch",  # "from" differs from the id in the key
)


class WireError(ValueError):
    """A message failed validation. ``reason`` is one of :data:`REASONS`; ``field`` names
    the offending field (dataclass name) or is ``""``."""

    def __init__(self, reason: str, detail: str = "", field: str = ""):
        self.reason = reason
        self.detail = detail
        self.field = field
        super().__init__(f"{reason}: {detail}" if detail else reason)

    def __reduce__(self):
        return (WireError, (self.reason, self.detail, self.field))


# --------------------------------------------------------------------------- keys


def _name(what: str, name: Any) -> str:
    if not is_valid_name(name):
        raise ValueError(f"invalid {what} {name!r}: 1 to 64 characters of [A-Za-z0-9_.-], not starting with '-' or '.'")
    return name


def _agent_key(fleet: str, agent_id: str, kind: str) -> str:
    return f"dmpc/{_name('fleet', fleet)}/agent/{_name('agent id', agent_id)}/{kind}"


def state_key(fleet: str, agent_id: str) -> str:
    return _agent_key(fleet, agent_id, "state")


def status_key(fleet: str, agent_id: str) -> str:
    return _agent_key(fleet, agent_id, "status")


def config_key(fleet: str, agent_id: str) -> str:
    return _agent_key(fleet, agent_id, "config")


def alive_key(fleet: str, agent_id: str) -> str:
    return _agent_key(fleet, agent_id, "alive")


def cmd_key(fleet: str, name: str) -> str:
    return f"dmpc/{_name('fleet', fleet)}/cmd/{_name('command name', name)}"


def mocap_key(fleet: str, agent_id: str) -> str:
    return f"dmpc/{_name('fleet', fleet)}/mocap/{_name('agent id', agent_id)}"


def truth_key(fleet: str, agent_id: str) -> str:
    """Where a simulated vehicle process publishes its true pose for the referee (never
    read by the daemons)."""
    return f"dmpc/{_name('fleet', fleet)}/truth/{_name('agent id', agent_id)}"


_AGENT_KINDS = ("state", "status", "config", "alive")


def parse_agent_key(key: Any) -> tuple[str, str, str] | None:
    """``"dmpc/<fleet>/agent/<id>/<kind>"`` -> ``(fleet, id, kind)`` for kind in state, plan,
    status, config, alive; ``"dmpc/<fleet>/mocap/<id>"`` -> ``(fleet, id, "mocap")``, likewise
    ``truth``; anything else -> None."""
    if not isinstance(key, str):
        return None
    parts = key.split("/")
    if len(parts) == 5 and parts[0] == "dmpc" and parts[2] == "agent" and parts[4] in _AGENT_KINDS:
        fleet, agent_id, kind = parts[1], parts[3], parts[4]
    elif len(parts) == 4 and parts[0] == "dmpc" and parts[2] in ("mocap", "truth"):
        fleet, agent_id, kind = parts[1], parts[3], parts[2]
    else:
        return None
    if not (is_valid_name(fleet) and is_valid_name(agent_id)):
        return None
    return fleet, agent_id, kind


# --------------------------------------------------------------------------- field checks


def _is_real(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _float(name: str, v: Any, *, nonneg: bool = False) -> float:
    if not _is_real(v):
        raise WireError("bad_field", f"{name}: expected a number, found {type(v).__name__}", name)
    try:
        f = float(v)
    except OverflowError:
        raise WireError("non_finite", f"{name}: out of float range", name) from None
    if not math.isfinite(f):
        raise WireError("non_finite", f"{name}: {f}", name)
    if nonneg and f < 0:
        raise WireError("bad_field", f"{name}: must be >= 0, found {f}", name)
    return f


def _int(name: str, v: Any) -> int:
    if not isinstance(v, (int, np.integer)) or isinstance(v, (bool, np.bool_)):
        raise WireError("bad_field", f"{name}: expected an int, found {type(v).__name__}", name)
    i = int(v)
    if not 0 <= i <= _MAX_INT:
        raise WireError("bad_field", f"{name}: must be in [0, 2**63), found {i}", name)
    return i


def _path_seq(name: str, v: Any) -> int:
    """A path number: -1 (no path), 0 (the mission's) or a command's (:func:`path_seq_of`)."""
    if not isinstance(v, (int, np.integer)) or isinstance(v, (bool, np.bool_)):
        raise WireError("bad_field", f"{name}: expected an int, found {type(v).__name__}", name)
    i = int(v)
    if not -1 <= i <= _MAX_INT:
        raise WireError("bad_field", f"{name}: must be in [-1, 2**63), found {i}", name)
    return i


def _floats(name: str, v: Any, max_len: int) -> tuple[float, ...]:
    """A list of at most ``max_len`` finite numbers (empty allowed)."""
    if isinstance(v, np.ndarray):
        if v.ndim != 1 or v.dtype.kind not in "iuf":
            raise WireError("bad_field", f"{name}: expected a list of numbers, found an array of shape {v.shape}", name)
        v = v.tolist()
    if not isinstance(v, (list, tuple)):
        raise WireError("bad_field", f"{name}: expected a list of numbers, found {type(v).__name__}", name)
    if len(v) > max_len:
        raise WireError("too_large", f"{name}: {len(v)} entries, at most {max_len}", name)
    return tuple(_float(f"{name}[{i}]", x) for i, x in enumerate(v))


def _bool(name: str, v: Any) -> bool:
    if not isinstance(v, (bool, np.bool_)):
        raise WireError("bad_field", f"{name}: expected a bool, found {type(v).__name__}", name)
    return bool(v)


def _choice(name: str, v: Any, options: tuple[str, ...]) -> str:
    if not isinstance(v, str) or v not in options:
        raise WireError("bad_field", f"{name}: expected one of {', '.join(options)}, found {v!r:.40}", name)
    return v


def _sender(name: str, v: Any) -> str:
    if not is_valid_name(v):
        raise WireError("bad_field", f"{name}: not a valid agent id: {v!r:.40}", name)
    return v


def _freeze(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)  # a copy
    a.setflags(write=False)
    return a


_PLAIN_NUMBERS = frozenset((float, int))
_SEQUENCES = frozenset((list, tuple))
_THREE = frozenset((3,))


def _list_array(v: list, rows: int | None, max_rows: int) -> np.ndarray | None:
    """The hot path of :func:`_array`, for what msgpack decodes (lists of int and float):
    the frozen float64 array if ``v`` is a valid one, else None (the full checks then say
    what is wrong). The same rules, fewer Python steps."""
    if rows is None:
        if len(v) != 3 or not _PLAIN_NUMBERS.issuperset(map(type, v)):
            return None
        flat = v
    else:
        if not 1 <= len(v) <= max_rows or type(v[0]) is not list:
            return None
        try:
            if set(map(len, v)) != _THREE:
                return None
        except TypeError:
            return None
        flat = list(itertools.chain.from_iterable(v))
        if not _PLAIN_NUMBERS.issuperset(map(type, flat)):  # rows that are not lists hold other types
            return None
    try:
        a = np.array(flat, dtype=np.float64)
    except (OverflowError, ValueError):
        return None
    if not math.isfinite(sum(flat)):  # NaN or inf in it, or finite values whose sum overflows (rare: the full checks then)
        return None
    if rows is not None:
        a = a.reshape(len(v), 3)
    a.setflags(write=False)
    return a


def _array(name: str, v: Any, rows: int | None, max_rows: int = 0) -> np.ndarray:
    """A (3,) vector (rows None) or an (L, 3) array with 1 <= L <= max_rows, finite float64.

    Lists/tuples are checked element by element (bool is not a number); ndarrays must have
    an integer or float dtype."""
    if type(v) is list:
        a = _list_array(v, rows, max_rows)
        if a is not None:
            return a
    if isinstance(v, np.ndarray):
        if v.dtype.kind not in "iuf":
            raise WireError("bad_field", f"{name}: array dtype {v.dtype} is not numeric", name)
        a = v.astype(np.float64)
        fresh = True
    elif isinstance(v, (list, tuple)):
        if rows is None:
            items: list[Any] = list(v)
        else:
            if len(v) > max_rows:
                raise WireError("too_large", f"{name}: {len(v)} rows, at most {max_rows}", name)
            if not (set(map(type, v)) <= _SEQUENCES and set(map(len, v)) <= _THREE):
                raise WireError("bad_field", f"{name}: expected rows of 3 numbers", name)
            items = list(itertools.chain.from_iterable(v))
        if not set(map(type, items)) <= _PLAIN_NUMBERS:  # the fast check; msgpack gives float and int
            for x in items:
                if not _is_real(x):
                    raise WireError("bad_field", f"{name}: expected numbers, found {type(x).__name__}", name)
        try:
            a = np.array(v, dtype=np.float64)
        except (OverflowError, ValueError):
            raise WireError("non_finite", f"{name}: value out of float range", name) from None
        fresh = True
    else:
        raise WireError("bad_field", f"{name}: expected an array, found {type(v).__name__}", name)
    if rows is None:
        if a.shape != (3,):
            raise WireError("bad_field", f"{name}: expected shape (3,), found {a.shape}", name)
    else:
        if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 1:
            raise WireError("bad_field", f"{name}: expected shape (L, 3) with L >= 1, found {a.shape}", name)
        if a.shape[0] > max_rows:
            raise WireError("too_large", f"{name}: {a.shape[0]} rows, at most {max_rows}", name)
    if not np.isfinite(a).all():
        raise WireError("non_finite", f"{name}: NaN or inf", name)
    if fresh:  # built here: nobody else holds it
        a.setflags(write=False)
        return a
    return _freeze(a)


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


def _equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and np.array_equal(a, b)
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


class _Msg:
    """Common part: field-wise equality that compares arrays by value."""

    TYPE = ""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_equal(getattr(self, f.name), getattr(other, f.name)) for f in fields(self))  # type: ignore[arg-type]

    __hash__ = None  # type: ignore[assignment]

    def _check_header(self) -> None:
        v = getattr(self, "v")
        if not isinstance(v, int) or isinstance(v, bool) or v != SCHEMA_VERSION:
            raise WireError("bad_version", f"v: expected {SCHEMA_VERSION}, found {v!r:.20}", "v")
        _sender("sender", getattr(self, "sender"))
        _set(self, "seq", _int("seq", getattr(self, "seq")))
        _set(self, "stamp_s", _float("stamp_s", getattr(self, "stamp_s")))


def planned_position(position_m: np.ndarray, predicted_m: np.ndarray, steps) -> np.ndarray:
    """Where a state at position ``position_m`` ((3,), or (S, 3) for S states) with the plan's
    predicted positions ``predicted_m`` ((P, 3) at steps 1..P, or (S, P, 3)) puts its agent
    ``steps`` ticks after the state's tick (an int, or (S,) ints >= 0): the position at step
    0, the plan's point at steps 1..P, its last point after that."""
    steps = np.asarray(steps, dtype=np.int64)
    pos, pred = np.asarray(position_m, float), np.asarray(predicted_m, float)
    if steps.ndim == 0:
        k = int(steps)
        return pos.copy() if k <= 0 else pred[min(k, len(pred)) - 1].copy()
    rows = np.arange(len(steps))
    on = pred[rows, np.clip(steps, 1, pred.shape[1]) - 1]
    return np.where((steps > 0)[:, None], on, pos)


# --------------------------------------------------------------------------- messages


@dataclass(frozen=True, kw_only=True, eq=False)
class StateMsg(_Msg):
    """An agent's own state at one tick and the plan made with it
    (``dmpc/<fleet>/agent/<id>/state``). The plan's fields left out (None) are an agent at
    rest: one zero input, its position held, status "uncontrolled" (what an anchor tells)."""

    v: int = SCHEMA_VERSION
    sender: str
    seq: int
    tick: int
    stamp_s: float  #: sender wall time
    position_m: np.ndarray  #: (3,)
    velocity_m_s: np.ndarray  #: (3,)
    offset_m: np.ndarray  #: (3,) its formation offset
    mode: str  #: one of MODES
    controlled: bool  #: False for an anchor
    #: the formation path in force: -1 none, 0 the mission's, else the number of the "goto" or
    #: "path" command that gave it (:func:`path_seq_of`)
    path_seq: int = -1
    #: (3,) the path's reference point p at this tick (world ENU); the agent's position when
    #: there is no path (None: the position)
    reference_m: np.ndarray | None = None
    heading_rad: float = 0.0  #: the path's heading theta at this tick (0 without a path)
    #: (L, 3) the plan's inputs from this tick on (m/s), 1 <= L <= MAX_PLAN_LEN (None: one zero input)
    plan_u_m_s: np.ndarray | None = None
    #: (P, 3) the positions the plan predicts at steps 1..P, 1 <= P <= MAX_PREDICTED_LEN (None: the position)
    predicted_m: np.ndarray | None = None
    status: str = SolveStatus.UNCONTROLLED.value  #: a SolveStatus value
    solve_time_s: float = 0.0  #: >= 0
    iterations: int = 0  #: >= 0
    work_s: float = 0.0  #: the daemon's work on this tick up to publishing it (s); 0 for a kept plan
    slack_max: float = 0.0  #: the largest slack the solve used on a safety row (0: every hard row held)

    TYPE = "state"

    def __post_init__(self) -> None:
        self._check_header()
        _set(self, "tick", _int("tick", self.tick))
        _set(self, "position_m", _array("position_m", self.position_m, None))
        _set(self, "velocity_m_s", _array("velocity_m_s", self.velocity_m_s, None))
        _set(self, "offset_m", _array("offset_m", self.offset_m, None))
        _choice("mode", self.mode, MODES)
        _set(self, "controlled", _bool("controlled", self.controlled))
        _set(self, "path_seq", _path_seq("path_seq", self.path_seq))
        ref = self.position_m if self.reference_m is None else _array("reference_m", self.reference_m, None)
        _set(self, "reference_m", ref)
        _set(self, "heading_rad", _float("heading_rad", self.heading_rad))
        u = _freeze(np.zeros((1, 3))) if self.plan_u_m_s is None else self.plan_u_m_s
        _set(self, "plan_u_m_s", _array("plan_u_m_s", u, 0, MAX_PLAN_LEN))
        pred = self.position_m[None, :] if self.predicted_m is None else self.predicted_m
        _set(self, "predicted_m", _array("predicted_m", pred, 0, MAX_PREDICTED_LEN))
        _choice("status", self.status, PLAN_STATUSES)
        _set(self, "solve_time_s", _float("solve_time_s", self.solve_time_s, nonneg=True))
        _set(self, "iterations", _int("iterations", self.iterations))
        _set(self, "work_s", _float("work_s", self.work_s, nonneg=True))
        _set(self, "slack_max", _float("slack_max", self.slack_max, nonneg=True))

    def position_at(self, tick: int) -> np.ndarray:
        """Where this state and its plan put the agent at ``tick`` (>= its own tick), without a
        newer state: its position at its own tick, the plan's predicted position at the
        steps after, the plan's last point past its end (a daemon that makes no new plan
        flies the plan in force and brakes at its end; docs/safety.md, "Ticks that miss
        their deadline"). (3,) m, a new array."""
        return planned_position(self.position_m, self.predicted_m, tick - self.tick)

    @property
    def plan(self) -> "PlanMsg":
        """The plan this state carries, as an object of its own (its arrays shared)."""
        return _new(PlanMsg, dict(v=self.v, sender=self.sender, seq=self.seq, tick=self.tick, stamp_s=self.stamp_s,
                                  plan_u_m_s=self.plan_u_m_s, predicted_m=self.predicted_m, status=self.status,
                                  solve_time_s=self.solve_time_s, iterations=self.iterations, work_s=self.work_s,
                                  slack_max=self.slack_max))


@dataclass(frozen=True, kw_only=True, eq=False)
class PlanMsg(_Msg):
    """An agent's plan at one tick: the plan a state message carries (:attr:`StateMsg.plan`),
    as a neighbour holds it. Not a message of its own on the wire since version 4."""

    v: int = SCHEMA_VERSION
    sender: str
    seq: int
    tick: int
    stamp_s: float
    plan_u_m_s: np.ndarray  #: (L, 3), 1 <= L <= MAX_PLAN_LEN
    predicted_m: np.ndarray  #: (P, 3), 1 <= P <= MAX_PREDICTED_LEN
    status: str  #: a SolveStatus value
    solve_time_s: float  #: >= 0
    iterations: int  #: >= 0
    work_s: float = 0.0  #: the daemon's work on this tick up to publishing it (s); 0 for a kept plan
    slack_max: float = 0.0  #: the largest slack the solve used on a safety row (0: every hard row held)

    TYPE = "plan"

    def __post_init__(self) -> None:
        self._check_header()
        _set(self, "tick", _int("tick", self.tick))
        _set(self, "plan_u_m_s", _array("plan_u_m_s", self.plan_u_m_s, 0, MAX_PLAN_LEN))
        _set(self, "predicted_m", _array("predicted_m", self.predicted_m, 0, MAX_PREDICTED_LEN))
        _choice("status", self.status, PLAN_STATUSES)
        _set(self, "solve_time_s", _float("solve_time_s", self.solve_time_s, nonneg=True))
        _set(self, "iterations", _int("iterations", self.iterations))
        _set(self, "work_s", _float("work_s", self.work_s, nonneg=True))
        _set(self, "slack_max", _float("slack_max", self.slack_max, nonneg=True))


@dataclass(frozen=True, kw_only=True, eq=False)
class CmdMsg(_Msg):
    """A fleet command (``dmpc/<fleet>/cmd/<name>``), its fields stored read-only.

    ``offsets`` (agent id -> (3,)) is non-empty for "formation" and empty otherwise.
    "goto" (one waypoint) and "path" (1 to :data:`MAX_WAYPOINTS`) give ``points_m`` (M, 3),
    world ENU, and either ``speed_m_s`` > 0 (along the polyline from where the formation's
    reference is at the command's tick) or ``times_s`` (M,), the arrival time at each
    waypoint counted from that tick, increasing, the first > 0; ``headings_deg`` (M,) is
    the formation's heading at each waypoint (empty: it keeps its heading). Every other
    command has them empty (``points_m`` of shape (0, 3)) or zero. ``reason`` is a
    human-readable line (at most :data:`MAX_REASON_LEN` printable characters) that "hold"
    and "land" may carry (a daemon holding its fleet says why); empty for the others."""

    v: int = SCHEMA_VERSION
    sender: str
    seq: int
    stamp_s: float
    command: str  #: one of COMMANDS
    offsets: Mapping[str, np.ndarray] = field(default_factory=dict)
    points_m: np.ndarray | None = None  #: (M, 3) waypoints of "goto" (M = 1) and "path"; None: (0, 3)
    speed_m_s: float = 0.0  #: >= 0: the speed along the waypoints (0: times_s gives the timing)
    times_s: tuple[float, ...] = ()  #: arrival time at each waypoint after the command's tick (s)
    headings_deg: tuple[float, ...] = ()  #: heading at each waypoint (deg, counter-clockwise from east)
    reason: str = ""  #: why ("hold", "land"), for the logs

    TYPE = "cmd"

    def __post_init__(self) -> None:
        self._check_header()
        c = _choice("command", self.command, COMMANDS)
        offs = self.offsets
        if not isinstance(offs, Mapping):
            raise WireError("bad_field", f"offsets: expected a map, found {type(offs).__name__}", "offsets")
        if len(offs) > MAX_AGENTS:
            raise WireError("too_large", f"offsets: {len(offs)} entries, at most {MAX_AGENTS}", "offsets")
        out: dict[str, np.ndarray] = {}
        for k, val in offs.items():
            if not is_valid_name(k):
                raise WireError("bad_field", f"offsets: not a valid agent id: {k!r:.40}", "offsets")
            out[k] = _array(f"offsets[{k}]", val, None)
        if (c == "formation") != bool(out):
            need = "non-empty" if c == "formation" else "empty"
            raise WireError("bad_field", f"offsets: must be {need} for command {c!r}", "offsets")
        _set(self, "offsets", types.MappingProxyType(out))
        self._check_path(c)
        r = self.reason
        if not isinstance(r, str):
            raise WireError("bad_field", f"reason: expected a string, found {type(r).__name__}", "reason")
        if len(r) > MAX_REASON_LEN:
            raise WireError("too_large", f"reason: {len(r)} characters, at most {MAX_REASON_LEN}", "reason")
        if not r.isprintable():  # it goes into every daemon's log: no line breaks, no control characters
            raise WireError("bad_field", "reason: must be printable characters only (no line breaks or control characters)",
                            "reason")
        if r and c not in ("hold", "land"):
            raise WireError("bad_field", f"reason: must be empty for command {c!r} (only hold and land carry one)", "reason")

    def _check_path(self, c: str) -> None:
        pts = self.points_m
        moving = c in PATH_COMMANDS
        if pts is None or (isinstance(pts, (list, tuple, np.ndarray)) and len(pts) == 0):
            if moving:
                raise WireError("bad_field", f"points_m: command {c!r} needs {'one waypoint' if c == 'goto' else 'waypoints'}",
                                "points_m")
            empty = np.zeros((0, 3))
            empty.setflags(write=False)
            _set(self, "points_m", empty)
        elif not moving:
            raise WireError("bad_field", f"points_m: must be empty for command {c!r}", "points_m")
        else:
            a = _array("points_m", pts, 0, MAX_WAYPOINTS)
            if c == "goto" and len(a) != 1:
                raise WireError("bad_field", f"points_m: command 'goto' takes one waypoint, found {len(a)}", "points_m")
            _set(self, "points_m", a)
        n = len(self.points_m)
        speed = _float("speed_m_s", self.speed_m_s, nonneg=True)
        if speed > MAX_SPEED_M_S:
            raise WireError("bad_field", f"speed_m_s: at most {MAX_SPEED_M_S:g} m/s, found {speed:g}", "speed_m_s")
        _set(self, "speed_m_s", speed)
        times = _floats("times_s", self.times_s, MAX_WAYPOINTS)
        headings = _floats("headings_deg", self.headings_deg, MAX_WAYPOINTS)
        _set(self, "times_s", times)
        _set(self, "headings_deg", headings)
        if not moving:
            for name, v in (("speed_m_s", speed), ("times_s", times), ("headings_deg", headings)):
                if v:
                    raise WireError("bad_field", f"{name}: must be empty (zero) for command {c!r}", name)
            return
        if (speed > 0) == bool(times):
            raise WireError("bad_field", "speed_m_s: give either speed_m_s > 0 or times_s, "
                            f"{'not both' if times else 'one of them'} (command {c!r})", "speed_m_s")
        if times:
            if len(times) != n:
                raise WireError("bad_field", f"times_s: {len(times)} times for {n} points_m rows (one each)", "times_s")
            if times[0] <= 0 or times[-1] > MAX_TIME_S:
                raise WireError("bad_field", f"times_s: must lie in (0, {MAX_TIME_S:g}] s after the command, "
                                f"found {times[0]:g} .. {times[-1]:g}", "times_s")
            for i in range(1, n):
                if times[i] <= times[i - 1]:
                    raise WireError("bad_field", f"times_s: must increase: times_s[{i}] = {times[i]:g} s after "
                                    f"times_s[{i - 1}] = {times[i - 1]:g} s", "times_s")
        if headings and len(headings) != n:
            raise WireError("bad_field", f"headings_deg: {len(headings)} headings for {n} points_m rows (one each, or none)",
                            "headings_deg")
        if any(abs(h) > 36000.0 for h in headings):
            raise WireError("bad_field", "headings_deg: each within +-36000 deg", "headings_deg")


def path_seq_of(cmd: CmdMsg) -> int:
    """The fleet-wide number of the path a "goto" or "path" command gives: the same on every
    daemon and in the operator's tool (it depends on the sender and its sequence number
    only), never -1 or 0 (none, the mission's). A state shows it once its agent flies it."""
    import hashlib

    h = hashlib.blake2b(f"{cmd.sender}\0{cmd.seq}".encode(), digest_size=8).digest()
    return (int.from_bytes(h, "big") & (2**62 - 1)) or 1


def _id_map(name: str, v: Any) -> dict[str, Any]:
    if not isinstance(v, Mapping):
        raise WireError("bad_field", f"{name}: expected a map, found {type(v).__name__}", name)
    if len(v) > MAX_AGENTS:
        raise WireError("too_large", f"{name}: {len(v)} entries, at most {MAX_AGENTS}", name)
    for k in v:
        if not is_valid_name(k):
            raise WireError("bad_field", f"{name}: not a valid id or reason: {k!r:.40}", name)
    return dict(v)


@dataclass(frozen=True, kw_only=True, eq=False)
class StatusMsg(_Msg):
    """An agent's health and counters, about once a second
    (``dmpc/<fleet>/agent/<id>/status``). Counters run from the daemon's start.

    ``links`` maps each neighbour heard to ``(received, first_seq, last_seq)`` of its
    valid state messages, so the loss on the link j -> i is
    ``last_seq - first_seq + 1 - received`` from i's status alone. ``drops`` counts the
    messages i rejected, by :data:`REASONS`. The lag and age figures cover the last
    (about a thousand) ticks: ``lag99_s`` is the p99 of tick start minus its grid time,
    ``age*_s`` the median and p99 of a neighbour state's age when a tick used it
    (the time of use minus its sender's stamp). ``alive`` lists the neighbours whose
    liveliness token is present."""

    v: int = SCHEMA_VERSION
    sender: str
    seq: int
    stamp_s: float
    mode: str  #: one of MODES
    driver: str  #: driver name
    driver_healthy: bool
    ticks: int  #: ticks run
    deadline_misses: int  #: ticks whose work overran the next grid time
    fallbacks: int  #: ticks that flew the brake fallback
    lag99_s: float
    age50_s: float
    age99_s: float
    links: Mapping[str, tuple[int, int, int]] = field(default_factory=dict)
    drops: Mapping[str, int] = field(default_factory=dict)
    alive: tuple[str, ...] = ()

    TYPE = "status"

    def __post_init__(self) -> None:
        self._check_header()
        _choice("mode", self.mode, MODES)
        if not is_valid_name(self.driver):
            raise WireError("bad_field", f"driver: not a valid name: {self.driver!r:.40}", "driver")
        _set(self, "driver_healthy", _bool("driver_healthy", self.driver_healthy))
        for name in ("ticks", "deadline_misses", "fallbacks"):
            _set(self, name, _int(name, getattr(self, name)))
        for name in ("lag99_s", "age50_s", "age99_s"):
            _set(self, name, _float(name, getattr(self, name), nonneg=True))
        links: dict[str, tuple[int, int, int]] = {}
        for k, val in _id_map("links", self.links).items():
            if not isinstance(val, (list, tuple)) or len(val) != 3:
                raise WireError("bad_field", f"links[{k}]: expected [received, first_seq, last_seq]", "links")
            links[k] = tuple(_int(f"links[{k}]", x) for x in val)  # type: ignore[assignment]
        _set(self, "links", types.MappingProxyType(links))
        drops = {k: _int(f"drops[{k}]", x) for k, x in _id_map("drops", self.drops).items()}
        _set(self, "drops", types.MappingProxyType(drops))
        al = self.alive
        if not isinstance(al, (list, tuple)) or len(al) > MAX_AGENTS or not all(is_valid_name(a) for a in al):
            raise WireError("bad_field", "alive: expected a list of agent ids", "alive")
        _set(self, "alive", tuple(al))


_MAX_MISSION_DEPTH = 32  #: nesting of ConfigMsg.mission (a mission_to_dict is 4 deep)


def _deeper_than(obj: Any, limit: int) -> bool:
    stack = [(obj, 0)]
    while stack:
        x, depth = stack.pop()
        if isinstance(x, (Mapping, list, tuple)):
            if depth >= limit:
                return True
            stack.extend((c, depth + 1) for c in (x.values() if isinstance(x, Mapping) else x))
    return False


@dataclass(frozen=True, kw_only=True, eq=False)
class ConfigMsg(_Msg):
    """What a daemon flies, published at start and every few seconds
    (``dmpc/<fleet>/agent/<id>/config``), so that a recording alone holds the mission.
    ``mission`` is :func:`agentd.config.mission.mission_to_dict` of the daemon's mission; only
    its shape (a map) is checked here, :func:`agentd.config.mission.parse_mission` checks the rest."""

    v: int = SCHEMA_VERSION
    sender: str
    seq: int
    stamp_s: float
    driver: str
    mission: Mapping[str, Any] = field(default_factory=dict)

    TYPE = "config"

    def __post_init__(self) -> None:
        self._check_header()
        if not is_valid_name(self.driver):
            raise WireError("bad_field", f"driver: not a valid name: {self.driver!r:.40}", "driver")
        m = self.mission
        if not isinstance(m, Mapping) or not m or not all(isinstance(k, str) for k in m):
            raise WireError("bad_field", "mission: expected a non-empty map with string keys", "mission")
        if _deeper_than(m, _MAX_MISSION_DEPTH):  # else deepcopy's recursion decides, by the caller's stack
            raise WireError("bad_field", f"mission: nested deeper than {_MAX_MISSION_DEPTH} levels", "mission")
        _set(self, "mission", types.MappingProxyType(copy.deepcopy(dict(m))))  # the caller's dict may change later


@dataclass(frozen=True, kw_only=True, eq=False)
class MocapMsg(_Msg):
    """An external pose of one body (``dmpc/<fleet>/mocap/<id>``): a motion-capture bridge
    or an emulator. ``sender`` is the body's id (it must match the key); ``stamp_s`` is the
    time of the measurement (wall clock)."""

    v: int = SCHEMA_VERSION
    sender: str
    seq: int
    stamp_s: float
    position_m: np.ndarray  #: (3,) world ENU
    yaw_rad: float  #: heading, counter-clockwise from east

    TYPE = "mocap"

    def __post_init__(self) -> None:
        self._check_header()
        _set(self, "position_m", _array("position_m", self.position_m, None))
        _set(self, "yaw_rad", _float("yaw_rad", self.yaw_rad))


@dataclass(frozen=True, kw_only=True, eq=False)
class TruthMsg(_Msg):
    """The true pose of one simulated vehicle (``dmpc/<fleet>/truth/<id>``), published by
    the vehicle process itself at a fixed high rate (>= 100 Hz) for the referee: what the
    vehicle really did, whatever its daemon knows or publishes. ``stamp_s`` is the
    vehicle's own time of the sample (wall clock)."""

    v: int = SCHEMA_VERSION
    sender: str
    seq: int
    stamp_s: float
    position_m: np.ndarray  #: (3,) world ENU
    velocity_m_s: np.ndarray  #: (3,) world ENU
    yaw_rad: float  #: heading, counter-clockwise from east

    TYPE = "truth"

    def __post_init__(self) -> None:
        self._check_header()
        _set(self, "position_m", _array("position_m", self.position_m, None))
        _set(self, "velocity_m_s", _array("velocity_m_s", self.velocity_m_s, None))
        _set(self, "yaw_rad", _float("yaw_rad", self.yaw_rad))


Msg = StateMsg | CmdMsg | StatusMsg | ConfigMsg | MocapMsg | TruthMsg

# dataclass field -> wire key, per message type (the header first)
_HEADER = (("v", "v"), ("sender", "from"), ("seq", "seq"))
_WIRE: dict[str, tuple[type, tuple[tuple[str, str], ...]]] = {
    "state": (
        StateMsg,
        _HEADER
        + (("tick", "tick"), ("stamp_s", "t"), ("position_m", "p"), ("velocity_m_s", "vel"),
           ("offset_m", "off"), ("mode", "mode"), ("controlled", "ctl"), ("path_seq", "pseq"), ("reference_m", "ref"),
           ("heading_rad", "hdg"), ("plan_u_m_s", "u"), ("predicted_m", "pred"), ("status", "st"),
           ("solve_time_s", "solve"), ("iterations", "it"), ("work_s", "work"), ("slack_max", "slack")),
    ),
    "cmd": (CmdMsg, _HEADER + (("stamp_s", "t"), ("command", "cmd"), ("offsets", "offs"), ("points_m", "pts"),
                               ("speed_m_s", "speed"), ("times_s", "times"), ("headings_deg", "hdgs"), ("reason", "why"))),
    "status": (
        StatusMsg,
        _HEADER
        + (("stamp_s", "t"), ("mode", "mode"), ("driver", "drv"), ("driver_healthy", "drv_ok"),
           ("ticks", "ticks"), ("deadline_misses", "miss"), ("fallbacks", "fb"), ("lag99_s", "lag99"),
           ("age50_s", "age50"), ("age99_s", "age99"), ("links", "links"), ("drops", "drops"),
           ("alive", "alive")),
    ),
    "config": (ConfigMsg, _HEADER + (("stamp_s", "t"), ("driver", "drv"), ("mission", "mission"))),
    "mocap": (MocapMsg, _HEADER + (("stamp_s", "t"), ("position_m", "p"), ("yaw_rad", "yaw"))),
    "truth": (TruthMsg, _HEADER + (("stamp_s", "t"), ("position_m", "p"), ("velocity_m_s", "vel"), ("yaw_rad", "yaw"))),
}
#: fields whose default in code is None (filled in by the message): never None on the wire
_NONE_IS_DEFAULT = {"state": (("reference_m", "ref"), ("plan_u_m_s", "u"), ("predicted_m", "pred")),
                    "cmd": (("points_m", "pts"),)}
#: the keys of each message type on the wire ("type" included)
_KEYS: dict[str, frozenset[str]] = {t: frozenset(key for _, key in spec) | {"type"} for t, (_cls, spec) in _WIRE.items()}


# --------------------------------------------------------------------------- encode / decode


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()  # float64 -> nested lists of Python floats
    if isinstance(v, Mapping):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    return v


def encode(msg: Msg) -> bytes:
    """A validated message -> msgpack bytes (a map with short keys and a "type" field)."""
    for name, (cls, spec) in _WIRE.items():
        if type(msg) is cls:
            break
    else:
        raise TypeError(f"encode: expected StateMsg, CmdMsg, StatusMsg, ConfigMsg, MocapMsg or TruthMsg, found {type(msg).__name__}")
    d: dict[str, Any] = {"type": name}
    for attr, key in spec:
        d[key] = _plain(getattr(msg, attr))
    out = msgpack.packb(d, use_bin_type=True)
    if len(out) > MAX_PAYLOAD_BYTES:
        raise WireError("too_large", f"encoded size {len(out)} > {MAX_PAYLOAD_BYTES}")
    return out


def _wire_value(v: Any) -> Any:
    """What msgpack is given for a scalar field value: numpy's as Python's, anything else as
    it is (the checks then decide)."""
    t = type(v)
    if t is np.float64 or t is np.float32:
        return float(v)
    if t is np.int64 or t is np.bool_:
        return v.item()
    return v


def encode_fields(kind: str, **values: Any) -> bytes:
    """``encode(cls(**values))`` for a state or truth message (``kind``), the same bytes
    in fewer steps when the values are plain (float64 arrays, floats, ints): a daemon's own
    state and plan, every tick. Checked as strictly as the message checks
    them (the decode side's scalar checks, float64 arrays of the right shapes, finite
    values); anything unusual goes through the message itself, which converts it or raises
    WireError naming the field."""
    cls, spec = _WIRE[kind]
    if kind == "state" and values.get("reference_m", ()) is None:
        values["reference_m"] = values.get("position_m")
    if kind == "state" and (values.get("plan_u_m_s") is None or values.get("predicted_m") is None):
        return encode(cls(**values))  # a plan left to its default: the message fills it in
    d: dict[str, Any] = {"type": kind, "v": SCHEMA_VERSION}
    try:
        for attr, key in spec[1:]:
            d[key] = _wire_value(values[attr])
    except KeyError:  # a field left to its default: the message fills it in
        return encode(cls(**values))
    scalars, arrays = _OWN[kind]
    if values.get("v", SCHEMA_VERSION) != SCHEMA_VERSION or not scalars(d, d["from"]) \
            or not all(_own_array(d[key], rows, most) for key, rows, most in arrays):
        return encode(cls(**values))
    total = 0.0
    for key, rows, _most in arrays:
        d[key] = x = d[key].tolist()
        total += sum(x) if rows is None else sum(map(sum, x))
    if not math.isfinite(total):  # NaN or inf in them, or finite values whose sum overflows (rare)
        return encode(cls(**values))
    out = msgpack.packb(d, use_bin_type=True)
    if len(out) > MAX_PAYLOAD_BYTES:
        raise WireError("too_large", f"encoded size {len(out)} > {MAX_PAYLOAD_BYTES}")
    return out


_UNPACK_LIMITS = dict(
    max_str_len=MAX_PAYLOAD_BYTES,  # the payload limit bounds every string anyway
    max_bin_len=0,
    max_array_len=MAX_PREDICTED_LEN,
    max_map_len=MAX_AGENTS,
    max_ext_len=0,
)


def _unpack(payload: Any) -> Any:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError("not_msgpack", f"payload is {type(payload).__name__}, not bytes")
    n = memoryview(payload).nbytes
    if n > MAX_PAYLOAD_BYTES:
        raise WireError("too_large", f"payload is {n} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        return msgpack.unpackb(bytes(payload), raw=False, strict_map_key=False, use_list=True, **_UNPACK_LIMITS)
    except Exception as e:  # msgpack raises ValueError subclasses, TypeError, UnicodeDecodeError, ...
        if "exceeds max" in str(e):
            raise _over_limit(bytes(payload), e) from None
        raise WireError("not_msgpack", f"{type(e).__name__}: {str(e)[:80]}") from None


def _over(obj: Any) -> bool:
    """Whether ``obj`` holds what the unpack limits refuse: bin, ext, a too long array or map."""
    stack = [obj]
    while stack:
        x = stack.pop()
        if isinstance(x, (bytes, msgpack.ExtType, msgpack.Timestamp)):
            return True
        if isinstance(x, list):
            if len(x) > MAX_PREDICTED_LEN:
                return True
            stack.extend(x)
        elif isinstance(x, dict):
            if len(x) > MAX_AGENTS:
                return True
            stack.extend(x)
            stack.extend(x.values())
    return False


def _over_limit(payload: bytes, err: Exception) -> WireError:
    """The error of a payload that trips an unpack limit, naming the top-level key that holds
    the oversized value (unpacked once more without the limits; the payload size bounds it),
    or not_msgpack when the payload is no complete msgpack anyway (a length header that
    promises more than there is)."""
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=False, use_list=True)
    except Exception as e:
        return WireError("not_msgpack", f"{type(e).__name__}: {str(e)[:80]}")
    where = "top level"
    if isinstance(obj, dict) and len(obj) <= MAX_AGENTS:
        for k, v in obj.items():
            if _over(k) or _over(v):
                where = k[:40] if isinstance(k, str) else f"map key {k!r:.40}"
                break
    return WireError("too_large", f"{where}: {str(err)[:80]}")


_MODE_SET = frozenset(MODES)
_STATUS_SET = frozenset(PLAN_STATUSES)


def _count(v: Any, low: int = 0) -> bool:
    """Whether ``v`` is what msgpack gives for a valid counter: an int in [low, 2**63)."""
    return type(v) is int and low <= v <= _MAX_INT


def _finite(v: Any) -> bool:
    """Whether ``v`` is what msgpack gives for a valid float field: a finite float."""
    return type(v) is float and math.isfinite(v)


def _new(cls: type, values: dict[str, Any]) -> Msg:
    """A message of ``cls`` with these (already valid) field values, without re-checking them."""
    msg = object.__new__(cls)
    msg.__dict__.update(values)
    return msg


def _fast_state(d: dict, sender: Any) -> StateMsg | None:
    """The StateMsg of a map with exactly the state keys, as our own encoder writes it (every
    float a float, every vector and row a list of 3 floats), built with the fewest steps:
    the 4 vectors and the plan's rows go into one array, and the message's arrays are
    read-only views of it. None when anything is unusual, and the full checks of StateMsg
    then decide (and say what is wrong). Never accepts what the full checks refuse: each
    check here is as strict or stricter."""
    if not (_state_scalars(d, sender) and _plan_scalars(d)):
        return None
    u, pred = d["u"], d["pred"]
    if type(u) is not list or type(pred) is not list:
        return None
    nu, npred = len(u), len(pred)
    if not (1 <= nu <= MAX_PLAN_LEN and 1 <= npred <= MAX_PREDICTED_LEN):
        return None
    rows = [d["p"], d["vel"], d["off"], d["ref"], *u, *pred]
    if not _LIST_ONLY.issuperset(map(type, rows)) or set(map(len, rows)) != _THREE:
        return None
    flat = list(itertools.chain.from_iterable(rows))
    if not _FLOAT_ONLY.issuperset(map(type, flat)) or not math.isfinite(sum(flat)):  # as in _list_array
        return None
    a = np.array(flat, dtype=np.float64).reshape(len(rows), 3)
    a.setflags(write=False)  # and so are its views
    return _new(StateMsg, dict(v=SCHEMA_VERSION, sender=sender, seq=d["seq"], tick=d["tick"], stamp_s=d["t"],
                               position_m=a[0], velocity_m_s=a[1], offset_m=a[2], mode=d["mode"], controlled=d["ctl"],
                               path_seq=d["pseq"], reference_m=a[3], heading_rad=d["hdg"], plan_u_m_s=a[4 : 4 + nu],
                               predicted_m=a[4 + nu :], status=d["st"], solve_time_s=d["solve"], iterations=d["it"],
                               work_s=d["work"], slack_max=d["slack"]))


def _vectors(d: dict, keys: tuple[str, ...]) -> np.ndarray | None:
    """The (len(keys), 3) read-only float64 array of the map's 3-vectors under ``keys`` (each
    a list of 3 finite floats, as our encoder writes them; its rows are read-only views), or
    None when any is not."""
    vs = [d[k] for k in keys]
    if not all(type(v) is list and len(v) == 3 for v in vs):
        return None
    flat = list(itertools.chain.from_iterable(vs))
    if not _FLOAT_ONLY.issuperset(map(type, flat)) or not math.isfinite(sum(flat)):  # as in _list_array
        return None
    a = np.array(flat, dtype=np.float64).reshape(len(keys), 3)
    a.setflags(write=False)
    return a


def _fast_truth(d: dict, sender: Any) -> TruthMsg | None:
    """As :func:`_fast_state`, for a TruthMsg (a vehicle's true pose, 100 Hz per vehicle)."""
    if not _truth_scalars(d, sender):
        return None
    a = _vectors(d, ("p", "vel"))
    if a is None:
        return None
    return _new(TruthMsg, dict(v=SCHEMA_VERSION, sender=sender, seq=d["seq"], stamp_s=d["t"], position_m=a[0],
                               velocity_m_s=a[1], yaw_rad=d["yaw"]))


def _truth_scalars(d: dict, sender: Any) -> bool:
    return _count(d["seq"]) and _finite(d["t"]) and _finite(d["yaw"]) and is_valid_name(sender)


def _state_scalars(d: dict, sender: Any) -> bool:
    """Whether the state map's fields other than its vectors are plainly valid (the fast path)."""
    return (_count(d["seq"]) and _count(d["tick"]) and _finite(d["t"]) and _finite(d["hdg"]) and type(d["ctl"]) is bool
            and _count(d["pseq"], -1) and type(d["mode"]) is str and d["mode"] in _MODE_SET and is_valid_name(sender))


def _plan_scalars(d: dict) -> bool:
    """Whether the state map's plan fields other than its arrays are plainly valid (the fast path)."""
    solve, work, slack = d["solve"], d["work"], d["slack"]
    return (_finite(solve) and solve >= 0 and _finite(work) and work >= 0 and _finite(slack) and slack >= 0
            and _count(d["it"]) and type(d["st"]) is str and d["st"] in _STATUS_SET)


def _own_state_scalars(d: dict, sender: Any) -> bool:
    return _state_scalars(d, sender) and _plan_scalars(d)


def _own_array(a: Any, rows: int | None, max_rows: int = 0) -> bool:
    """Whether ``a`` is a float64 array of shape (3,) (rows None) or (L, 3) with
    1 <= L <= max_rows: what a daemon's own arrays are (the encode side's fast path; the
    caller checks that its values are finite)."""
    if type(a) is not np.ndarray or a.dtype != np.float64:
        return False
    if rows is None:
        if a.shape != (3,):
            return False
    elif a.ndim != 2 or a.shape[1] != 3 or not 1 <= a.shape[0] <= max_rows:
        return False
    return True


#: per message type: the scalar checks, and the arrays' keys with their (rows, max_rows)
_OWN = {
    "state": (_own_state_scalars, (("p", None, 0), ("vel", None, 0), ("off", None, 0), ("ref", None, 0),
                                   ("u", 0, MAX_PLAN_LEN), ("pred", 0, MAX_PREDICTED_LEN))),
    "truth": (_truth_scalars, (("p", None, 0), ("vel", None, 0))),
}


_FLOAT_ONLY = frozenset((float,))
_LIST_ONLY = frozenset((list,))
#: the message types with a fast path for the maps our own encoder writes
_FAST = {"state": _fast_state, "truth": _fast_truth}


def decode(payload: bytes, expected_type: str, key_sender: str | None = None) -> Msg:
    """msgpack bytes -> StateMsg / CmdMsg / StatusMsg / ConfigMsg / MocapMsg / TruthMsg
    (``expected_type`` "state" / "cmd" / "status" / "config" / "mocap" / "truth"), validated. ``key_sender``: the id in the key the message arrived on; the
    message's sender must equal it. Raises WireError on anything wrong, nothing else."""
    if expected_type not in _WIRE:
        raise ValueError(f"expected_type must be one of {', '.join(_WIRE)}, not {expected_type!r}")
    d = _unpack(payload)
    if not isinstance(d, dict):
        raise WireError("not_a_map", f"top level is {type(d).__name__}")
    exact = d.keys() == _KEYS[expected_type]  # the usual case: every key, each once, nothing else
    if not exact:
        for k in d:
            if not isinstance(k, str):
                raise WireError("bad_field", f"map key {k!r:.40} is not a string")
    v = d.get("v")
    if not isinstance(v, int) or isinstance(v, bool) or v != SCHEMA_VERSION:
        raise WireError("bad_version", f"v: expected {SCHEMA_VERSION}, found {v!r:.20}", "v")
    if "type" not in d:
        raise WireError("missing_field", "type", "type")
    if d["type"] != expected_type:
        raise WireError("wrong_type", f"expected {expected_type!r}, found {d['type']!r:.40}", "type")
    cls, spec = _WIRE[expected_type]
    fast = _FAST.get(expected_type) if exact else None
    if fast is not None and (key_sender is None or d["from"] == key_sender):
        msg = fast(d, d["from"])
        if msg is not None:
            return msg
    if not exact:
        unknown = sorted(set(d) - _KEYS[expected_type])
        if unknown:
            raise WireError("unknown_field", ", ".join(k[:40] or '""' for k in unknown[:5]))
        missing = [key for _, key in spec if key not in d]
        if missing:
            raise WireError("missing_field", ", ".join(missing))
    for attr, key in _NONE_IS_DEFAULT.get(expected_type, ()):
        if d[key] is None:  # None stands for the default in code only; on the wire the value is given
            raise WireError("bad_field", f"{attr}: expected an array, found None", attr)
    try:
        msg = cls(**{attr: d[key] for attr, key in spec})
    except WireError:
        raise
    except Exception as e:  # defensive: a validator missed a case; still only WireError out
        raise WireError("bad_field", f"{type(e).__name__}: {str(e)[:80]}") from None
    if key_sender is not None and msg.sender != key_sender:
        raise WireError("sender_mismatch", f"sender {msg.sender!r} on a key of {key_sender!r}", "sender")
    return msg


# --------------------------------------------------------------------------- drop counter


class DropCounter:
    """Counts rejected messages per reason and per key (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._total = 0
        self._by_reason: dict[str, int] = {}
        self._by_key: dict[str, dict[str, int]] = {}

    def add(self, key: str, reason: str | WireError) -> None:
        if isinstance(reason, WireError):
            reason = reason.reason
        with self._lock:
            self._total += 1
            self._by_reason[reason] = self._by_reason.get(reason, 0) + 1
            per = self._by_key.setdefault(key, {})
            per[reason] = per.get(reason, 0) + 1

    def snapshot(self) -> dict[str, Any]:
        """``{"total": n, "by_reason": {reason: n}, "by_key": {key: {reason: n}}}`` (a copy)."""
        with self._lock:
            return {
                "total": self._total,
                "by_reason": dict(self._by_reason),
                "by_key": {k: dict(v) for k, v in self._by_key.items()},
            }
