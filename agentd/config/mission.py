"""Mission files: one TOML file describes a whole fleet experiment.

A mission names the fleet, the MPC settings every agent shares (``[controller]``,
``[avoidance]``, ``[connectivity]``, ``[workspace]``, ``[[obstacles]]``), the agents
(``[[agents]]``: id, start, formation offset, whom it listens to, controlled or anchor)
and the batch simulator's settings (``[sim]``). The file layout is documented for users
in the README's "Mission files" section.

Everything is checked before anything runs. Every problem is a :class:`MissionError`
whose text names the file, the dotted key (``controller.Hu``, ``agents[2].listens_to``,
``obstacles[0].radius``) and what was expected; bad input never raises anything else.
:func:`load_mission` also refuses a formation that cannot be flown safely (offsets closer
than avoidance.D, a slot at a post or outside the workspace, a required edge longer than
connectivity.E, starts in violation): see :func:`_check_formation`.

The keys of ``[controller]`` (with ``[controller.adaptive_beta]`` and
``[controller.solver]``), ``[avoidance]``, ``[connectivity]`` and ``[sim]`` are read
from the fields of their dataclasses, so a field added to
:mod:`agentd.control.settings` becomes a mission key without touching this module
(it must then be documented in the README's "Mission files" section; a test checks that).

Public API: :class:`AgentSpec`, :class:`SimSettings`, :class:`Mission`,
:class:`MissionError`, :func:`load_mission`, :func:`parse_mission`,
:func:`apply_overrides`, :func:`mission_to_dict`, :func:`known_keys`.
"""

from __future__ import annotations

import copy
import difflib
import math
import os
import re
import sys
import typing
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, dataclass, field, fields, is_dataclass
from typing import Any, Literal

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

from agentd.control.errors import InvalidSettings
from agentd.config.faults import ClockOffset, FaultSettings, Outage, Partition
from agentd.control.settings import (
    AdaptiveBeta,
    AvoidanceSettings,
    ConnectivitySettings,
    ControllerSettings,
    MpcSettings,
    Obstacle,
    SolverSettings,
    Workspace,
)

__all__ = [
    "AgentSpec",
    "Mission",
    "MissionError",
    "SimSettings",
    "apply_overrides",
    "known_keys",
    "load_mission",
    "mission_to_dict",
    "parse_mission",
]

Vec3 = tuple[float, float, float]

#: Agent ids and fleet names become Zenoh key chunks (``dmpc/<fleet>/agent/<id>/state``).
_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")  # use with fullmatch: "$" would let a trailing newline in


def is_valid_name(name: object) -> bool:
    """Whether ``name`` may be an agent id or fleet name (it becomes a Zenoh key chunk)."""
    return isinstance(name, str) and _NAME_RE.fullmatch(name) is not None
_NAME_RULE = "1 to 64 characters out of letters, digits, '_', '-', '.', not starting with '-' or '.'"


# --------------------------------------------------------------------------- errors


class MissionError(ValueError):
    """A mission file (or an override) is wrong.

    ``str()`` is ``"<file>: <key>: <what was expected, what was found>"``; ``key`` is the
    dotted key inside the file (``controller.Hu``, ``agents[2].listens_to``) or ``""``
    for a problem with the file as a whole (missing file, TOML syntax error).
    """

    def __init__(self, source: str, key: str, message: str):
        self.source = str(source)
        self.key = str(key)
        self.message = str(message)
        super().__init__(self._text())

    def _text(self) -> str:
        return ": ".join(p for p in (self.source, self.key, self.message) if p)

    def __str__(self) -> str:
        return self._text()

    def __reduce__(self):  # keep it picklable (worker processes of the Monte Carlo runner)
        return (type(self), (self.source, self.key, self.message))


# --------------------------------------------------------------------------- dataclasses


def _check_vec(name: str, value: Any, n: int) -> None:
    ok = isinstance(value, tuple) and len(value) == n
    ok = ok and all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in value)
    if not ok:
        raise InvalidSettings(name, f"must be a tuple of {n} finite numbers; got {value!r}")


@dataclass(frozen=True)
class AgentSpec:
    """One agent of the fleet."""

    id: str  #: unique name, also its Zenoh key chunk
    start_m: Vec3  #: world ENU start position (m)
    offset_m: Vec3  #: formation offset d_i (m)
    listens_to: tuple[str, ...]  #: ids whose messages enter its consensus
    controlled: bool = True  #: False = anchor: publishes its state, never moves

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not _NAME_RE.fullmatch(self.id):
            raise InvalidSettings("agents.id", f"must be {_NAME_RULE}; got {self.id!r}")
        _check_vec("agents.start", self.start_m, 3)
        _check_vec("agents.offset", self.offset_m, 3)
        if not isinstance(self.listens_to, tuple) or not all(isinstance(j, str) for j in self.listens_to):
            raise InvalidSettings("agents.listens_to", f"must be a tuple of agent ids; got {self.listens_to!r}")
        if self.id in self.listens_to:
            raise InvalidSettings("agents.listens_to", f"agent {self.id!r} cannot listen to itself")
        seen: set[str] = set()
        for j in self.listens_to:
            if j in seen:
                raise InvalidSettings("agents.listens_to", f"lists {j!r} twice")
            seen.add(j)
        if not isinstance(self.controlled, bool):
            raise InvalidSettings("agents.controlled", f"must be true or false; got {self.controlled!r}")


@dataclass(frozen=True)
class SimSettings:
    """Table ``[sim]``: used by the batch simulator only."""

    max_steps: int = 400  #: steps per trial before it counts as failed
    neighbor_noise_std_m: float = 0.0  #: std (m) of Gaussian noise on perceived neighbour positions, per axis
    formation_tolerance_m: float = 0.05  #: reached when max pairwise ||z_i - z_j|| <= this (m)
    seed: int = 0  #: base seed of trial 0; trial t uses seed + t
    settle_s: float = 2.0  #: after first reaching the formation a trial flies on this long (s); a violation then counts too

    def __post_init__(self) -> None:
        if not (_is_number(self.settle_s) and math.isfinite(self.settle_s) and 0 <= self.settle_s <= 3600):
            raise InvalidSettings("sim.settle_s", f"must be a number of seconds in [0, 3600]; got {self.settle_s!r}")
        for name in ("max_steps", "seed"):
            v = getattr(self, name)
            low = 1 if name == "max_steps" else 0
            if not isinstance(v, int) or isinstance(v, bool) or v < low:
                raise InvalidSettings(f"sim.{name}", f"must be an integer >= {low}; got {v!r}")
        if not (math.isfinite(self.neighbor_noise_std_m) and self.neighbor_noise_std_m >= 0):
            raise InvalidSettings("sim.neighbor_noise_std_m", f"must be a finite number >= 0; got {self.neighbor_noise_std_m!r}")
        if not (math.isfinite(self.formation_tolerance_m) and self.formation_tolerance_m > 0):
            raise InvalidSettings("sim.formation_tolerance_m", f"must be a finite number > 0; got {self.formation_tolerance_m!r}")


@dataclass(frozen=True)
class Mission:
    """A resolved, validated mission."""

    name: str
    fleet: str  #: fleet name (Zenoh key prefix); defaults to name
    description: str
    mpc: MpcSettings  #: shared by every agent
    agents: tuple[AgentSpec, ...]
    sim: SimSettings = field(default_factory=SimSettings)
    source: str = "<memory>"  #: the file path as given
    faults: FaultSettings = field(default_factory=FaultSettings)  #: fault injection (all off by default)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise InvalidSettings("mission.name", f"must be a non-empty string; got {self.name!r}")
        if not isinstance(self.fleet, str) or not _NAME_RE.fullmatch(self.fleet):
            raise InvalidSettings("mission.fleet", f"must be {_NAME_RULE} (it is a Zenoh key chunk); got {self.fleet!r}")
        if not self.agents:
            raise InvalidSettings("agents", "at least one agent is required")
        first: dict[str, int] = {}
        for i, a in enumerate(self.agents):
            if a.id in first:
                raise InvalidSettings(f"agents[{i}].id", f"duplicate id {a.id!r} (already agents[{first[a.id]}].id)")
            first[a.id] = i
        for i, a in enumerate(self.agents):
            for j in a.listens_to:
                if j not in first:
                    known = ", ".join(first)
                    hint = _suggest(j, first)
                    raise InvalidSettings(
                        f"agents[{i}].listens_to", f"{j!r} is not an agent id of this mission (ids: {known}){hint}"
                    )
            if a.controlled and not a.listens_to and len(self.agents) > 1:  # (checked below the faults)
                pass
        for key, aid in self.faults.agents_named():
            if aid not in first:
                raise InvalidSettings(key, f"{aid!r} is not an agent id of this mission (ids: {', '.join(first)}){_suggest(aid, first)}")
        for i, a in enumerate(self.agents):
            if a.controlled and not a.listens_to and len(self.agents) > 1:
                raise InvalidSettings(
                    f"agents[{i}].listens_to",
                    f"controlled agent {a.id!r} listens to nobody, so it can never reach the formation; "
                    "list at least one id, or set controlled = false to make it an anchor",
                )

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(a.id for a in self.agents)

    def index(self, agent_id: str) -> int:
        """Position of an agent in the mission's order (KeyError if unknown)."""
        for i, a in enumerate(self.agents):
            if a.id == agent_id:
                return i
        raise KeyError(agent_id)

    @property
    def listens_to_indices(self) -> tuple[tuple[int, ...], ...]:
        """For each agent (mission order), the indices of the agents it listens to."""
        pos = {a.id: i for i, a in enumerate(self.agents)}
        return tuple(tuple(pos[j] for j in a.listens_to) for a in self.agents)


# --------------------------------------------------------------------------- schema


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


_REQUIRED: Any = _Required()


@dataclass(frozen=True)
class _Key:
    name: str  #: key in the file
    kind: str  #: bool | int | float | str | name | choice | vec3 | vec2 | bounds3 | ids
    default: Any = _REQUIRED
    attr: str = ""  #: dataclass attribute (default: name)
    choices: tuple[str, ...] = ()
    scalar_ok: bool = False  #: one number for a vec3 means all axes

    @property
    def required(self) -> bool:
        return self.default is _REQUIRED

    @property
    def field(self) -> str:
        return self.attr or self.name


@dataclass(frozen=True)
class _Table:
    name: str
    keys: tuple[_Key, ...] = ()
    tables: tuple[_Table, ...] = ()
    array: bool = False  #: array of tables ([[name]])
    required: bool = False
    attr: str = ""  #: attribute of the parent dataclass holding this table's object

    def key(self, name: str) -> _Key | None:
        return next((k for k in self.keys if k.name == name), None)

    def table(self, name: str) -> _Table | None:
        return next((t for t in self.tables if t.name == name), None)

    @property
    def allowed(self) -> list[str]:
        return [k.name for k in self.keys] + [t.name for t in self.tables]


def _keys_of(cls: type, required: tuple[str, ...] = (), skip: tuple[str, ...] = ()) -> tuple[tuple[_Key, ...], dict[str, type]]:
    """The mission keys of a settings dataclass, from its fields and type hints."""
    hints = typing.get_type_hints(cls)
    keys: list[_Key] = []
    subs: dict[str, type] = {}
    for f in fields(cls):
        if f.name in skip or f.metadata.get("internal"):  # set by the code, not a mission key
            continue
        tp = hints[f.name]
        if is_dataclass(tp):
            subs[f.name] = tp
            continue
        if f.name in required:
            default: Any = _REQUIRED
        elif f.default is not MISSING:
            default = f.default
        elif f.default_factory is not MISSING:
            default = f.default_factory()
        else:
            default = _REQUIRED
        if tp is bool:
            keys.append(_Key(f.name, "bool", default))
        elif tp is int:
            keys.append(_Key(f.name, "int", default))
        elif tp is float:
            keys.append(_Key(f.name, "float", default))
        elif tp is str:
            keys.append(_Key(f.name, "str", default))
        elif typing.get_origin(tp) is Literal:
            keys.append(_Key(f.name, "choice", default, choices=tuple(typing.get_args(tp))))
        elif tp == tuple[float, float, float]:
            keys.append(_Key(f.name, "vec3", default, scalar_ok=True))
        else:  # a new field type in settings.py: teach the loader about it
            raise TypeError(f"mission loader cannot map {cls.__name__}.{f.name} of type {tp!r}")
    return tuple(keys), subs


def _settings_table(name: str, cls: type, required: tuple[str, ...] = (), attr: str = "") -> _Table:
    keys, subs = _keys_of(cls, required)
    return _Table(name, keys, tuple(_settings_table(n, c, attr=n) for n, c in subs.items()), attr=attr or name)


_CLASSES: dict[str, type] = {
    "controller": ControllerSettings,
    "controller.adaptive_beta": AdaptiveBeta,
    "controller.solver": SolverSettings,
    "avoidance": AvoidanceSettings,
    "connectivity": ConnectivitySettings,
    "sim": SimSettings,
}

_ROOT = _Table(
    "",
    tables=(
        _Table(
            "mission",
            (_Key("name", "str"), _Key("fleet", "name", None), _Key("description", "str", "")),
            required=True,
        ),
        _settings_table("controller", ControllerSettings, required=("T", "Hp", "Hu")),
        _settings_table("avoidance", AvoidanceSettings),
        _settings_table("connectivity", ConnectivitySettings),
        _Table(
            "workspace",
            (
                _Key("min", "bounds3", Workspace().min_m, attr="min_m"),
                _Key("max", "bounds3", Workspace().max_m, attr="max_m"),
            ),
        ),
        _Table(
            "obstacles",
            (_Key("center", "vec2", attr="center_xy_m"), _Key("radius", "float", 0.0, attr="radius_m")),
            array=True,
        ),
        _settings_table("sim", SimSettings),
        _Table(
            "faults",
            _keys_of(FaultSettings, skip=("partitions", "clock_offsets", "driver_dropouts", "crashes"))[0],
            tables=(
                _Table("partitions", (_Key("a", "name"), _Key("b", "name"), _Key("start_s", "float", 0.0),
                                      _Key("duration_s", "float", 5.0)), array=True, attr="partitions"),
                _Table("clock_offsets", (_Key("agent", "name"), _Key("offset_s", "float", 0.0)), array=True, attr="clock_offsets"),
                _Table("driver_dropouts", (_Key("agent", "name"), _Key("start_s", "float", 0.0),
                                           _Key("duration_s", "float", 1.0)), array=True, attr="driver_dropouts"),
                _Table("crashes", (_Key("agent", "name"), _Key("start_s", "float", 0.0),
                                   _Key("duration_s", "float", 1.0)), array=True, attr="crashes"),
            ),
        ),
        _Table(
            "agents",
            (
                _Key("id", "name"),
                _Key("start", "vec3", attr="start_m"),
                _Key("offset", "vec3", attr="offset_m"),
                _Key("listens_to", "ids", None),
                _Key("controlled", "bool", True),
            ),
            array=True,
            required=True,
        ),
    ),
)


def known_keys() -> list[str]:
    """Every key a mission file may hold, dotted (``controller.solver.max_iter``,
    ``agents[].start``), in file order."""
    out: list[str] = []

    def walk(t: _Table, prefix: str) -> None:
        for k in t.keys:
            out.append(prefix + k.name)
        for s in t.tables:
            walk(s, prefix + s.name + ("[]." if s.array else "."))

    walk(_ROOT, "")
    return out


# --------------------------------------------------------------------------- value checks


def _type_name(v: Any) -> str:
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, int):
        return "integer"
    if isinstance(v, float):
        return "float"
    if isinstance(v, str):
        return "string"
    if isinstance(v, (list, tuple)):
        return "array"
    if isinstance(v, Mapping):
        return "table"
    if v is None:
        return "null"
    return type(v).__name__


def _show(v: Any, limit: int = 60) -> str:
    if isinstance(v, bool):
        s = "true" if v else "false"
    elif isinstance(v, float):
        s = "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    elif isinstance(v, int):
        if abs(v) < 10**30:
            s = str(v)
        else:  # str() refuses more than 4300 digits (a TOML hex literal can have them)
            digits = len(str(abs(v))) if abs(v) < 10**4000 else math.floor(math.log10(abs(v))) + 1
            s = f"<{digits}-digit integer>"
    elif isinstance(v, (list, tuple)):
        s = "[" + ", ".join(_show(c, 20) for c in v[:8]) + (", ..." if len(v) > 8 else "") + "]"
    elif isinstance(v, Mapping):
        return "a table"
    else:
        s = repr(v)
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _found(v: Any) -> str:
    t = _type_name(v)
    if t == "table":
        return "found a table"
    if t == "null":
        return "found null"
    return f"found {t} {_show(v)}"


def _suggest(word: Any, options: Sequence[str] | Mapping[str, Any]) -> str:
    """"; did you mean 'x'?" for the closest option (case-insensitive), or ""."""
    if not isinstance(word, str):
        return ""
    opts = list(options)
    lowered = {o.lower(): o for o in opts}
    hit = difflib.get_close_matches(word.lower(), list(lowered), n=1, cutoff=0.6)
    return f"; did you mean {lowered[hit[0]]!r}?" if hit else ""


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _to_float(v: Any, src: str, where: str, *, allow_inf: bool = False) -> float:
    if not _is_number(v):
        raise MissionError(src, where, f"expected a number, {_found(v)}")
    try:
        x = float(v)
    except OverflowError:
        raise MissionError(src, where, f"expected a number of float range, {_found(v)}") from None
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        raise MissionError(src, where, f"expected a finite number, {_found(v)}")
    return x


def _vector(v: Any, n: int, src: str, where: str, *, allow_inf: bool = False, scalar_ok: bool = False) -> tuple[float, ...]:
    names = "[x, y, z]" if n == 3 else "[x, y]"
    what = f"an array of {n} {'numbers' if allow_inf else 'finite numbers'} {names}"
    if scalar_ok:
        what += " or one number for every axis"
        if _is_number(v):
            x = _to_float(v, src, where, allow_inf=allow_inf)
            return (x,) * n
    if not isinstance(v, (list, tuple)):
        raise MissionError(src, where, f"expected {what}, {_found(v)}")
    if len(v) != n:
        raise MissionError(src, where, f"expected {what}, found an array of {len(v)} elements {_show(v)}")
    out = []
    for i, c in enumerate(v):
        if allow_inf and isinstance(c, str) and c.strip().lower() in ("inf", "+inf", "-inf"):
            out.append(-math.inf if c.strip().startswith("-") else math.inf)  # JSON form of mission_to_dict
            continue
        if not _is_number(c):
            raise MissionError(src, where, f"expected {what}, found {_show(v)}: element {i} is a {_type_name(c)}")
        try:
            x = float(c)
        except OverflowError:
            raise MissionError(src, where, f"expected {what}, found {_show(v)}: element {i} is out of float range") from None
        if math.isnan(x) or (math.isinf(x) and not allow_inf):
            raise MissionError(src, where, f"expected {what}, found {_show(v)}: element {i} is not finite")
        out.append(x)
    return tuple(out)


def _convert(v: Any, k: _Key, src: str, where: str) -> Any:
    kind = k.kind
    if kind == "bool":
        if isinstance(v, bool):
            return v
        raise MissionError(src, where, f"expected a boolean (true or false), {_found(v)}")
    if kind == "int":
        if isinstance(v, int) and not isinstance(v, bool):
            if not -(2**63) <= v < 2**63:  # TOML integers are 64-bit; tomllib reads any size
                raise MissionError(src, where, f"expected an integer in 64-bit range, {_found(v)}")
            return v
        hint = ""
        if isinstance(v, float) and v.is_integer():
            hint = f" (write {int(v)} without a decimal point)"
        raise MissionError(src, where, f"expected an integer, {_found(v)}{hint}")
    if kind == "float":
        return _to_float(v, src, where)
    if kind in ("str", "name", "choice"):
        if not isinstance(v, str):
            raise MissionError(src, where, f"expected a string, {_found(v)}")
        if kind == "str" and k.required and not v:
            raise MissionError(src, where, "expected a non-empty string, found an empty one")
        if kind == "name" and not _NAME_RE.fullmatch(v):
            raise MissionError(src, where, f"expected {_NAME_RULE}, found {_show(v)}")
        if kind == "choice" and v not in k.choices:
            allowed = ", ".join(repr(c) for c in k.choices)
            raise MissionError(src, where, f"expected one of {allowed}, found {_show(v)}{_suggest(v, k.choices)}")
        return v
    if kind == "vec3":
        return _vector(v, 3, src, where, scalar_ok=k.scalar_ok)
    if kind == "vec2":
        return _vector(v, 2, src, where)
    if kind == "bounds3":
        return _vector(v, 3, src, where, allow_inf=True)
    if kind == "ids":
        if not isinstance(v, (list, tuple)):
            raise MissionError(src, where, f"expected an array of agent ids, {_found(v)}")
        for i, c in enumerate(v):
            if not isinstance(c, str):
                raise MissionError(src, where, f"expected an array of agent ids (strings), found {_show(v)}: element {i} is a {_type_name(c)}")
        return tuple(v)
    raise AssertionError(kind)  # pragma: no cover


# --------------------------------------------------------------------------- tables


def _as_table(v: Any, src: str, where: str) -> Mapping[str, Any]:
    if isinstance(v, Mapping):
        return v
    raise MissionError(src, where, f"expected a table ([{where}]), {_found(v)}")


def _check_unknown(t: Mapping[Any, Any], spec: _Table, src: str, prefix: str) -> None:
    allowed = spec.allowed
    for name in t:
        if name not in allowed:
            where = f"{prefix}{name}" if name != "" else f'{prefix}""'  # an empty key would vanish from the text
            what = "table" if isinstance(t[name], Mapping) or (prefix == "" and isinstance(t[name], list)) else "key"
            known = ", ".join(allowed)
            hint = _suggest(name, allowed)
            elsewhere = _tables_with_key(name)
            if elsewhere:
                hint = f"; {name!r} belongs in {' or '.join(elsewhere)}"
            raise MissionError(src, where, f"unknown {what}{hint} (known here: {known})")


def _tables_with_key(name: Any) -> list[str]:
    """The tables (as written in a file) that have a key called ``name``."""
    out: list[str] = []

    def walk(t: _Table, path: str) -> None:
        for sub in t.tables:
            sub_path = f"{path}.{sub.name}" if path else sub.name
            if sub.key(name) is not None:
                out.append(f"[[{sub_path}]]" if sub.array else f"[{sub_path}]")
            walk(sub, sub_path)

    walk(_ROOT, "")
    return out


def _leaves(t: Mapping[str, Any], spec: _Table, src: str, prefix: str) -> dict[str, Any]:
    """Check unknown and missing keys and the types of the leaves; kwargs by attribute."""
    _check_unknown(t, spec, src, prefix)
    kw: dict[str, Any] = {}
    for k in spec.keys:
        where = prefix + k.name
        if k.name in t:
            kw[k.field] = _convert(t[k.name], k, src, where)
        elif k.required:
            raise MissionError(src, where, f"required key is missing; expected {_expected_of(k)}")
    return kw


def _expected_of(k: _Key) -> str:
    return {
        "bool": "true or false",
        "int": "an integer",
        "float": "a number",
        "str": "a string",
        "name": "a string",
        "choice": "one of " + ", ".join(repr(c) for c in k.choices),
        "vec3": "an array of 3 numbers [x, y, z]",
        "vec2": "an array of 2 numbers [x, y]",
        "bounds3": "an array of 3 numbers [x, y, z]",
        "ids": "an array of agent ids",
    }[k.kind]


def _rekey(field_name: str, table: str, index: int) -> str:
    """``obstacles.radius`` -> ``obstacles[3].radius``."""
    if field_name.startswith(table + "."):
        return f"{table}[{index}]." + field_name[len(table) + 1 :]
    return field_name


def _settings(spec: _Table, cls: type, raw: Any, src: str, path: str) -> Any:
    t = _as_table(raw, src, path)
    kw = _leaves(t, spec, src, path + ".")
    for sub in spec.tables:
        sub_path = f"{path}.{sub.name}"
        kw[sub.attr] = _settings(sub, _CLASSES[sub_path], t.get(sub.name, {}), src, sub_path)
    try:
        return cls(**kw)
    except InvalidSettings as e:
        raise MissionError(src, e.field, e.message) from None


def _array_of_tables(raw: Any, src: str, name: str) -> list[Any]:
    if not isinstance(raw, (list, tuple)):
        raise MissionError(src, name, f"expected an array of tables ([[{name}]]), {_found(raw)}")
    return list(raw)


def _build(data: Mapping[str, Any], src: str) -> Mission:
    _check_unknown(data, _ROOT, src, "")
    spec = {t.name: t for t in _ROOT.tables}

    if "mission" not in data:
        raise MissionError(src, "mission", "required table [mission] is missing (it needs at least name = \"...\")")
    mt = _as_table(data["mission"], src, "mission")
    mkw = _leaves(mt, spec["mission"], src, "mission.")
    name = mkw["name"]
    fleet = mkw.get("fleet")
    if fleet is None:
        fleet = name
        if not _NAME_RE.fullmatch(fleet):
            raise MissionError(
                src, "mission.fleet", f"defaults to mission.name {name!r}, which is not a valid fleet name ({_NAME_RULE}); set fleet"
            )
    description = mkw.get("description", "")

    if "controller" not in data:
        raise MissionError(src, "controller", "required table [controller] is missing (it needs at least T, Hp, Hu)")
    controller = _settings(spec["controller"], ControllerSettings, data["controller"], src, "controller")
    avoidance = _settings(spec["avoidance"], AvoidanceSettings, data.get("avoidance", {}), src, "avoidance")
    connectivity = _settings(spec["connectivity"], ConnectivitySettings, data.get("connectivity", {}), src, "connectivity")

    wt = _as_table(data.get("workspace", {}), src, "workspace")
    try:
        workspace = Workspace(**_leaves(wt, spec["workspace"], src, "workspace."))
    except InvalidSettings as e:
        raise MissionError(src, e.field, e.message) from None

    obstacles = []
    for i, raw in enumerate(_array_of_tables(data.get("obstacles", []), src, "obstacles")):
        where = f"obstacles[{i}]"
        ot = _as_table(raw, src, where)
        try:
            obstacles.append(Obstacle(**_leaves(ot, spec["obstacles"], src, where + ".")))
        except InvalidSettings as e:
            raise MissionError(src, _rekey(e.field, "obstacles", i), e.message) from None

    try:
        mpc = MpcSettings(controller, avoidance, connectivity, workspace, tuple(obstacles))
    except InvalidSettings as e:
        raise MissionError(src, e.field, e.message) from None

    sim = _settings(spec["sim"], SimSettings, data.get("sim", {}), src, "sim")
    faults = _faults(spec["faults"], data.get("faults", {}), src)

    if "agents" not in data:
        raise MissionError(src, "agents", "required: at least one [[agents]] table")
    raw_agents = _array_of_tables(data["agents"], src, "agents")
    if not raw_agents:
        raise MissionError(src, "agents", "expected at least one agent, found none")
    agent_kw = []
    for i, raw in enumerate(raw_agents):
        where = f"agents[{i}]"
        agent_kw.append(_leaves(_as_table(raw, src, where), spec["agents"], src, where + "."))
    all_ids = [kw["id"] for kw in agent_kw]
    agents = []
    for i, kw in enumerate(agent_kw):
        if kw.get("listens_to") is None:  # default: every other agent, in file order
            kw["listens_to"] = tuple(j for j in all_ids if j != kw["id"])
        try:
            agents.append(AgentSpec(**kw))
        except InvalidSettings as e:
            raise MissionError(src, _rekey(e.field, "agents", i), e.message) from None

    try:
        return Mission(name, fleet, description, mpc, tuple(agents), sim, src, faults)
    except InvalidSettings as e:
        raise MissionError(src, e.field, e.message) from None


_FAULT_ENTRIES = {"partitions": Partition, "clock_offsets": ClockOffset, "driver_dropouts": Outage, "crashes": Outage}


def _faults(spec: _Table, raw: Any, src: str) -> FaultSettings:
    t = _as_table(raw, src, "faults")
    kw = _leaves(t, spec, src, "faults.")
    for sub in spec.tables:
        entries = []
        for i, item in enumerate(_array_of_tables(t.get(sub.name, []), src, f"faults.{sub.name}")):
            where = f"faults.{sub.name}[{i}]"
            try:
                entries.append(_FAULT_ENTRIES[sub.name](**_leaves(_as_table(item, src, where), sub, src, where + ".")))
            except InvalidSettings as e:  # an Outage names driver_dropouts: say which table it was
                leaf = e.field.rsplit(".", 1)[-1]
                raise MissionError(src, f"{where}.{leaf}", e.message) from None
        kw[sub.attr] = tuple(entries)
    try:
        return FaultSettings(**kw)
    except InvalidSettings as e:
        raise MissionError(src, e.field, e.message) from None


# --------------------------------------------------------------------------- overrides


def _parse_override_value(text: str) -> Any:
    """A TOML value (``5``, ``1e-3``, ``true``, ``[1, 2, 3]``, ``"s"``), else the bare string."""
    try:
        parsed = tomllib.loads("v = " + text)
    except (ValueError, RecursionError):  # TOMLDecodeError, int()'s digit limit, deep nesting
        return text
    if set(parsed) != {"v"}:
        return text
    return parsed["v"]


def _override_path(key: str, src: str, ov: str) -> list[str | int]:
    """Dotted key -> path of table names, array indices and the final key; checked against the schema."""
    norm = re.sub(r"\[\s*(\d+)\s*\]", r".\1", key)
    parts = [p.strip() for p in norm.split(".")]
    if not key or any(not p for p in parts):
        raise MissionError(src, key, f"override {ov!r}: expected dotted.key=value (like controller.Hp=20)")
    node = _ROOT
    path: list[str | int] = []
    shown = ""
    i = 0
    while i < len(parts):
        p = parts[i]
        shown = f"{shown}.{p}" if shown else p
        sub, leaf = node.table(p), node.key(p)
        if sub is not None:
            path.append(p)
            if sub.array and i + 1 < len(parts):
                i += 1
                if not parts[i].isdigit():
                    rest = parts[i:] if sub.key(parts[i]) else parts[i + 1 :] or [sub.keys[0].name]
                    raise MissionError(
                        src,
                        key,
                        f"override {ov!r}: {shown} is an array of tables; address an entry by its index, "
                        f"like {shown}.0.{'.'.join(rest)}",
                    )
                path.append(int(parts[i]))
                shown = f"{shown}[{parts[i]}]"
            node = sub
        elif leaf is not None:
            if i + 1 < len(parts):
                raise MissionError(src, key, f"override {ov!r}: {shown} is a value, not a table")
            path.append(p)
        else:
            where = "the top level" if node is _ROOT else f"[{'.'.join(str(x) for x in path if isinstance(x, str))}]"
            raise MissionError(src, key, f"override {ov!r}: unknown key {p!r} in {where}{_suggest(p, node.allowed)} (known: {', '.join(node.allowed)})")
        i += 1
    return path


def _dotted(path: Sequence[str | int]) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


def apply_overrides(data: Mapping[str, Any], overrides: Sequence[str] | str, source: str) -> dict:
    """Apply ``dotted.key=value`` overrides to a raw mission dict; returns a new dict.

    The input is not modified. Tables that are missing are created; entries of arrays of
    tables must exist (``agents.0.controlled=false`` or ``agents[0].controlled=false``).
    Values are parsed as TOML values; what does not parse is taken as a bare string.
    """
    src = str(source)
    if not isinstance(data, Mapping):
        raise MissionError(src, "", f"expected a table of mission tables, {_found(data)}")
    out = copy.deepcopy(dict(data))
    if isinstance(overrides, str):
        overrides = (overrides,)
    for ov in overrides:
        if not isinstance(ov, str) or "=" not in ov:
            raise MissionError(src, str(ov), f"override {ov!r}: expected dotted.key=value (like controller.Hp=20)")
        key, _, text = ov.partition("=")
        key = key.strip()
        path = _override_path(key, src, ov)
        value = _parse_override_value(text.strip())
        node: Any = out
        for depth, p in enumerate(path[:-1]):
            here = _dotted(path[: depth + 1])
            nxt = path[depth + 1]
            if isinstance(p, int):
                child = node[p] if p < len(node) else None
                if child is None:
                    raise MissionError(src, here, f"override {ov!r}: there is no entry {p} (the file has {len(node)})")
            else:
                if p not in node:
                    if isinstance(nxt, int):
                        raise MissionError(src, here, f"override {ov!r}: the file has no [[{p}]] entries")
                    node[p] = {}
                child = node[p]
            want_array = isinstance(nxt, int)
            if want_array and not isinstance(child, list):
                raise MissionError(src, here, f"override {ov!r}: expected an array of tables here, {_found(child)}")
            if not want_array and not isinstance(child, dict):
                raise MissionError(src, here, f"override {ov!r}: expected a table here, {_found(child)}")
            node = child
        last = path[-1]
        if isinstance(last, int):
            if last >= len(node):
                raise MissionError(src, _dotted(path), f"override {ov!r}: there is no entry {last} (the file has {len(node)})")
        node[last] = value
    return out


# --------------------------------------------------------------------------- formation check


#: A distance within this of its limit counts as at the limit: offsets exactly D apart
#: (written in decimal, so a rounding error away) are allowed.
_LIMIT_TOL_M = 1e-9
#: Problems of one kind named in full in the error; the rest are counted.
_NAMED = 3


def _num(x: float) -> str:
    """A length for an error text: millimetres, trailing zeros dropped."""
    s = f"{x:.3f}".rstrip("0").rstrip(".")
    return "0" if s in ("", "-0") else s


def _dist(x: float, limit: float) -> str:
    """``x`` for a text that compares it with ``limit``: never rounded onto the limit."""
    s = _num(x)
    return f"{x:.9g}" if s == _num(limit) else s


def _point(v: Sequence[float]) -> str:
    return "(" + ", ".join(_num(c) for c in v) + ")"


def _listing(first: str, rest: list[str], noun: str) -> str:
    """``first; also r1, r2 and K more <noun>`` with at most :data:`_NAMED` named."""
    shown, more = rest[: _NAMED - 1], len(rest) - (_NAMED - 1)
    if not shown:
        return first
    tail = ", ".join(shown)
    if more > 0:
        tail += f" and {more} more {noun}"
    return f"{first}; also {tail}"


def _formation_centres(m: Mission) -> tuple[list[Vec3 | None], str]:
    """Where each agent's formation slot is centred, and how to say it.

    Predefined path: each agent's reference at the path's last step. Local consensus
    with anchors: the anchors' z = start - offset (their mean, said to be expected, if
    they disagree). Local consensus without: the mean of every z_i, an expectation (the
    agents agree on some centre, not necessarily that one), and the text says so. ``None``
    for an agent whose path diverges (the controllers refuse that mission when built)."""
    z = [tuple(s - d for s, d in zip(a.start_m, a.offset_m)) for a in m.agents]
    n = len(m.agents)
    if m.mpc.controller.reference == "predefined_path":
        import inspect

        import numpy as np

        from agentd.control.consensus import ConsensusPath, euler_consensus_stable, laplacian

        graph = m.listens_to_indices
        if not euler_consensus_stable(m.mpc.controller.T, graph)[0]:
            return [None] * n, ""
        steps = inspect.signature(ConsensusPath).parameters["max_steps"].default  # the path holds its value there
        step = np.eye(n) - m.mpc.controller.T * laplacian(graph)
        with np.errstate(all="ignore"):  # huge starts overflow: then no slot is checked (inf/nan compare false)
            final = np.linalg.matrix_power(step, steps) @ np.asarray(z, float)
        return [tuple(float(c) for c in row) for row in final], \
            "the final point of its predefined path (controller.reference = 'predefined_path')"
    anchors = [i for i, a in enumerate(m.agents) if not a.controlled]
    if anchors:
        c = tuple(sum(z[i][k] for i in anchors) / len(anchors) for k in range(3))
        names = ", ".join(m.agents[i].id for i in anchors)
        agree = all(math.dist(z[i], c) <= _LIMIT_TOL_M for i in anchors)
        if agree:
            what = f"the formation centre fixed by anchor{'s' if len(anchors) > 1 else ''} {names} (start - offset)"
        else:
            what = f"the expected formation centre (mean of start - offset of anchors {names})"
        return [c] * n, what
    c = tuple(sum(zi[k] for zi in z) / n for k in range(3))
    return [c] * n, "the expected formation centre (mean of start - offset)"


def _post_clearance(xy: Sequence[float], m: Mission) -> list[tuple[int, float, float]]:
    """The posts whose surface ``xy`` is closer to than avoidance.D: (index, distance to the axis, radius + D)."""
    D = m.mpc.avoidance.D
    out = []
    for k, ob in enumerate(m.mpc.obstacles):
        d = math.hypot(xy[0] - ob.center_xy_m[0], xy[1] - ob.center_xy_m[1])
        if d < ob.radius_m + D - _LIMIT_TOL_M:
            out.append((k, d, ob.radius_m + D))
    return out


def _post_text(m: Mission, k: int, d: float, limit: float) -> str:
    ob = m.mpc.obstacles[k]
    return (f"{_dist(d, limit)} m (x-y) from the axis of post obstacles[{k}] at (obstacles[{k}].center[0], obstacles[{k}].center[1]) "
            f"= {_point(ob.center_xy_m)}, closer than obstacles[{k}].radius + avoidance.D = {_num(ob.radius_m)} + {_num(m.mpc.avoidance.D)} m")


def _pairs_closer_than(points_m, D: float) -> list[tuple[int, int, float]]:
    """Index pairs (i < j) of world-ENU points (m) whose x-y distance is below ``D``, with it."""
    out = []
    for i in range(len(points_m)):
        for j in range(i + 1, len(points_m)):
            d = math.hypot(points_m[i][0] - points_m[j][0], points_m[i][1] - points_m[j][1])
            if d < D - _LIMIT_TOL_M:
                out.append((i, j, d))
    return out


def _formation_problems(m: Mission) -> tuple[str, str] | None:
    """The first kind of problem that makes the formation unsafe to fly: (key, message)."""
    ag, D = m.agents, m.mpc.avoidance.D

    # 0. too few neighbour slots for the safety argument (docs/safety.md, "Neighbour slots")
    from agentd.control.mpc import slot_plan

    try:
        slot_plan(m.mpc, len(ag) - 1)
    except InvalidSettings as e:
        return e.field, f"{e.message} (the fleet has {len(ag)} agents)"

    # 1. offsets closer than D (x-y): the formation itself is a collision
    close = _pairs_closer_than([a.offset_m for a in ag], D)
    if close:
        i, j, d = close[0]
        first = f"agents {ag[i].id} and {ag[j].id}: formation offsets {_dist(d, D)} m apart (x-y), closer than avoidance.D = {_num(D)} m"
        rest = [f"{ag[a].id} and {ag[b].id} ({_dist(e, D)} m)" for a, b, e in close[1:]]
        return f"agents[{j}].offset", _listing(first, rest, "pairs")

    # 2. a required edge longer than connectivity.E (3-D): an agent keeps E from those it listens to
    cn = m.mpc.connectivity
    if cn.mode != "none":
        pos = {a.id: i for i, a in enumerate(ag)}
        far, seen = [], set()
        for i, a in enumerate(ag):
            if not a.controlled:  # an anchor runs no controller: it keeps nobody
                continue
            for jid in a.listens_to:
                j = pos[jid]
                pair = (min(i, j), max(i, j))
                d = math.dist(a.offset_m, ag[j].offset_m)
                if pair not in seen and d > cn.E + _LIMIT_TOL_M:
                    seen.add(pair)
                    far.append((i, j, d))
        if far:
            i, j, d = far[0]
            first = (f"agents {ag[i].id} and {ag[j].id}: formation offsets {_dist(d, cn.E)} m apart, farther than connectivity.E = "
                     f"{_num(cn.E)} m, but {ag[i].id} listens to {ag[j].id} and connectivity (connectivity.mode = {cn.mode!r}) "
                     "keeps them within E")
            rest = [f"{ag[a].id} and {ag[b].id} ({_dist(e, cn.E)} m)" for a, b, e in far[1:]]
            return f"agents[{i}].listens_to", _listing(first, rest, "edges")

    # 3. where the formation will be: every controlled agent's slot clear of the posts and inside the workspace
    centres, what = _formation_centres(m)
    slots = [(i, tuple(c + d for c, d in zip(centres[i], a.offset_m)))
             for i, a in enumerate(ag) if a.controlled and centres[i] is not None]
    hits = [(i, s, k, d, lim) for i, s in slots for k, d, lim in _post_clearance(s, m)]
    if hits:
        i, s, k, d, lim = hits[0]
        first = (f"agent {ag[i].id}: its formation slot {_point(s)} (= {what} {_point(centres[i])} + offset) is "
                 + _post_text(m, k, d, lim))
        rest = [f"{ag[a].id} (obstacles[{b}], {_dist(e, l)} m)" for a, _, b, e, l in hits[1:]]
        return f"agents[{i}].offset", _listing(first, rest, "slots")
    ws = m.mpc.workspace
    out = []
    for i, s in slots:
        sides = []  # (where, how far)
        for k, axis in enumerate("xyz"):
            at = f"{axis} = {_num(s[k])} m"
            if s[k] < ws.min_m[k] - _LIMIT_TOL_M:
                sides.append((at, f"{_dist(ws.min_m[k] - s[k], 0)} m below workspace.min[{k}] = {_num(ws.min_m[k])} m"))
            elif s[k] > ws.max_m[k] + _LIMIT_TOL_M:
                sides.append((at, f"{_dist(s[k] - ws.max_m[k], 0)} m beyond workspace.max[{k}] = {_num(ws.max_m[k])} m"))
        if sides:
            out.append((i, s, sides))
    if out:
        i, s, sides = out[0]
        first = (f"agent {ag[i].id}: its formation slot {_point(s)} (= {what} {_point(centres[i])} + offset) is outside the "
                 f"workspace: {', '.join(f'{at} is {far}' for at, far in sides)}")
        rest = [f"{ag[a].id} ({', '.join(at for at, _ in b)})" for a, _, b in out[1:]]
        return f"agents[{i}].offset", _listing(first, rest, "slots")

    # 4. the starts: the mission would begin in violation
    close = _pairs_closer_than([a.start_m for a in ag], D)
    if close:
        i, j, d = close[0]
        first = (f"agents {ag[i].id} and {ag[j].id}: starts {_dist(d, D)} m apart (x-y), closer than avoidance.D = {_num(D)} m, "
                 "so the mission would start in violation")
        rest = [f"{ag[a].id} and {ag[b].id} ({_dist(e, D)} m)" for a, b, e in close[1:]]
        return f"agents[{j}].start", _listing(first, rest, "pairs")
    hits = [(i, k, d, lim) for i, a in enumerate(ag) for k, d, lim in _post_clearance(a.start_m, m)]
    if hits:
        i, k, d, lim = hits[0]
        first = f"agent {ag[i].id}: its start {_point(ag[i].start_m)} is {_post_text(m, k, d, lim)}, so the mission would start in violation"
        rest = [f"{ag[a].id} (obstacles[{b}], {_dist(e, l)} m)" for a, b, e, l in hits[1:]]
        return f"agents[{i}].start", _listing(first, rest, "starts")
    return None


def _check_formation(m: Mission, overrides: Sequence[str] | str = ()) -> None:
    """Refuse a mission whose formation cannot be flown safely, before anything runs.

    Distances to other agents and to posts are horizontal (x-y), like the avoidance;
    connectivity is 3-D. In this order, the first kind found is a :class:`MissionError`
    naming the agents and the distance (up to three of that kind, then a count):

    1. two formation offsets closer than ``avoidance.D``;
    2. (connectivity on) an agent listens to one whose offset is farther than ``connectivity.E``;
    3. a controlled agent's slot (formation centre + offset) within ``avoidance.D`` of a
       post's surface, or outside the workspace. The centre is the predefined path's
       final point, the anchors' start - offset, or, for local consensus without anchors,
       the mean of start - offset: an expectation, and the text says so;
    4. two starts closer than ``avoidance.D``, or a start within it of a post's surface.

    Limits are inclusive: offsets exactly D apart are allowed.
    """
    found = _formation_problems(m)
    if found is None:
        return
    key, message = found
    for k, ov in _override_keys(overrides):
        if key == k or key.startswith(k + ".") or k in message:
            message += f" (set by override {ov!r})"
            break
    raise MissionError(m.source, key, message)


# --------------------------------------------------------------------------- entry points


def _override_keys(overrides: Sequence[str] | str) -> list[tuple[str, str]]:
    if isinstance(overrides, str):
        overrides = (overrides,)
    out = []
    for ov in overrides:
        if isinstance(ov, str) and "=" in ov:
            key = re.sub(r"\.(\d+)(?=\.|$)", r"[\1]", ov.partition("=")[0].strip())
            out.append((key, ov))
    return out


def parse_mission(data: Mapping[str, Any], source: str = "<memory>", overrides: Sequence[str] = ()) -> Mission:
    """Validate a raw mission dict (as ``tomllib`` returns it) and build the :class:`Mission`.

    ``overrides`` are applied first (see :func:`apply_overrides`); ``data`` is not modified.
    """
    src = str(source)
    try:
        raw = apply_overrides(data, overrides, src)
    except RecursionError:  # absurdly deep in-memory data
        raise MissionError(src, "", "data nested too deeply") from None
    try:
        return _build(raw, src)
    except MissionError as e:
        for key, ov in _override_keys(overrides):
            if e.key == key or e.key.startswith(key + ".") or e.key.startswith(key + "["):
                raise MissionError(e.source, e.key, f"{e.message} (set by override {ov!r})") from None
        raise
    except RecursionError:
        raise MissionError(src, "", "data nested too deeply") from None


def _syntax_message(err: Exception, text: str) -> str:
    msg = str(err)
    m = re.match(r"^(.*) \(at line (\d+), column (\d+)\)$", msg, re.S)
    if m:
        return f"TOML syntax error at line {m.group(2)}, column {m.group(3)}: {m.group(1)}"
    m = re.match(r"^(.*) \(at end of document\)$", msg, re.S)
    if m:
        return f"TOML syntax error at the end of the file (line {text.count(chr(10)) + 1}): {m.group(1)}"
    return f"TOML syntax error: {msg}"


def load_mission(path: str | os.PathLike[str], overrides: Sequence[str] = ()) -> Mission:
    """Read, override and validate a mission file. Raises only :class:`MissionError`."""
    src = os.fspath(path) if isinstance(path, os.PathLike) else str(path)
    try:
        with open(src, "rb") as f:
            raw_bytes = f.read()
    except FileNotFoundError:
        raise MissionError(src, "", "no such mission file") from None
    except IsADirectoryError:
        raise MissionError(src, "", "is a directory, not a mission file") from None
    except OSError as e:
        raise MissionError(src, "", f"cannot read the mission file: {e.strerror or e}") from None
    try:
        text = raw_bytes.decode("utf-8")
    except UnicodeDecodeError as e:
        raise MissionError(src, "", f"not UTF-8 text (byte {e.start})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise MissionError(src, "", _syntax_message(e, text)) from None
    except RecursionError:
        raise MissionError(src, "", "TOML nested too deeply") from None
    except ValueError as e:  # tomllib lets int()'s limit through: an integer of more than 4300 digits
        raise MissionError(src, "", f"TOML value out of range: {str(e).split(';')[0]}") from None
    mission = parse_mission(data, src, overrides)
    _check_formation(mission, overrides)  # a formation that cannot be flown safely fails here, before anything runs
    return mission


def _jsonable(v: Any) -> Any:
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if isinstance(v, (list, tuple)):
        return [_jsonable(c) for c in v]
    return v


def _table_dict(obj: Any, spec: _Table) -> dict[str, Any]:
    out = {k.name: _jsonable(getattr(obj, k.field)) for k in spec.keys}
    for sub in spec.tables:
        out[sub.name] = _table_dict(getattr(obj, sub.attr), sub)
    return out


def mission_to_dict(m: Mission) -> dict[str, Any]:
    """The resolved mission as plain JSON-able data, in the file's layout.

    Every key is present with its resolved value (defaults filled in, listens_to
    resolved); tuples become lists; the infinite workspace bounds become the strings
    ``"inf"`` / ``"-inf"`` (the only non-finite values a mission holds). ``source`` is
    not included. ``parse_mission(mission_to_dict(m), m.source) == m``. Weights that come
    from ``convergence_time_s`` are written as the file gives them (beta = gamma = 0): the
    controller solves them again for each agent's share of the consensus reference.
    """
    spec = {t.name: t for t in _ROOT.tables}
    controller = _table_dict(m.mpc.controller, spec["controller"])
    if m.mpc.controller.weights_tau_s > 0:  # weights from convergence_time_s: solved per tick, so written as asked
        controller["beta"] = controller["gamma"] = 0.0
    return {
        "mission": {"name": m.name, "fleet": m.fleet, "description": m.description},
        "controller": controller,
        "avoidance": _table_dict(m.mpc.avoidance, spec["avoidance"]),
        "connectivity": _table_dict(m.mpc.connectivity, spec["connectivity"]),
        "workspace": _table_dict(m.mpc.workspace, spec["workspace"]),
        "obstacles": [_table_dict(o, spec["obstacles"]) for o in m.mpc.obstacles],
        "sim": _table_dict(m.sim, spec["sim"]),
        "faults": {
            **{k.name: _jsonable(getattr(m.faults, k.field)) for k in spec["faults"].keys},
            **{sub.name: [_table_dict(e, sub) for e in getattr(m.faults, sub.attr)] for sub in spec["faults"].tables},
        },
        "agents": [_table_dict(a, spec["agents"]) for a in m.agents],
    }


def retime_overrides(m: Mission, period_s: float) -> list[str]:
    """The ``--set`` overrides that put mission ``m`` on a clock of ``period_s`` while
    keeping every tick's problem: with V = T U the displacement per tick, the input
    penalty gamma ||U||^2 is (gamma / T^2) ||V||^2, so gamma scales by (T' / T)^2 and the
    input bounds by T / T'; the tracking and safety terms are in positions and do not
    change. The flight then takes the same ticks, T' / T times longer in real time.
    (Only ``controller.T`` changed instead makes a different problem; at T = 0.05 with
    the T = 0.01 weights the formation-4-post fleet drifts off after forming.) A mission
    whose weights come from ``convergence_time_s`` (no beta, no gamma) needs only the new
    ``controller.T``: its weights are solved for the same behaviour in seconds at any T."""
    if not (isinstance(period_s, (int, float)) and math.isfinite(period_s) and period_s > 0):
        raise ValueError(f"period must be a finite number > 0 s, not {period_s!r}")
    c = m.mpc.controller
    r = period_s / c.T

    def num(x: float) -> str:
        return repr(round(float(x), 12))

    def vec(v) -> str:
        return "[" + ",".join(num(x / r) for x in v) + "]"  # no spaces: one shell word

    if c.weights_tau_s > 0:
        # weights from convergence_time_s are solved at every T for the same behaviour in
        # seconds: the new clock is all there is to change (writing the solved beta and a
        # scaled gamma would turn that off)
        return [f"controller.T={num(period_s)}"]
    out = [f"controller.T={num(period_s)}", f"controller.gamma={num(c.gamma * r * r)}",
           f"controller.u_min={vec(c.u_min)}", f"controller.u_max={vec(c.u_max)}"]
    if c.solver.time_limit_s > 0:
        out.append(f"controller.solver.time_limit_s={num(c.solver.time_limit_s * r)}")
    return out
