"""Machine files: one TOML file per daemon says what this machine flies and how.

A machine file names the mission file of the fleet (``mission = "path"``), the agent this
machine flies (``[agent]``), its driver (``[driver]`` and one ``[driver.<name>]`` table of
settings per driver), how its Zenoh session meets the others (``[zenoh]``), the daemon's
policies (``[daemon]``) and its log (``[log]``). :func:`load_machine` reads one into a
:class:`agentd.config.machine_settings.MachineConfig`; the README's "Machine files" section
documents every key (a test checks that).

Like mission files, machine files are strict: every problem is a :class:`MachineError`
whose text names the file, the dotted key (``zenoh.listen``, ``driver.kinematic.tau_s``)
and what was expected; bad input never raises anything else. A problem inside the
included mission stays a :class:`agentd.config.mission.MissionError` naming the mission file;
a mission path that leads nowhere is a :class:`MachineError` on the key ``mission``.

The keys of ``[zenoh]``, ``[daemon]``, ``[log]`` and ``[driver.<name>]`` are the fields of
their dataclasses in :mod:`agentd.config.machine_settings` (tuples are arrays in the file), so a
field added there becomes a machine key without touching this module. Drivers are
registered in :data:`DRIVER_SETTINGS`: one line ``"name": SettingsClass`` per driver.

Relative paths in a file (``mission``, ``log.file``, ``log.record``, the ``zenoh.tls_*_file``
keys and every string field of a driver's settings whose name ends in ``_file``, ``_path``
or ``_dir``) are resolved
against the directory of the machine file and stored absolute; ``~`` is expanded.

Public API: :data:`DRIVER_SETTINGS`, :class:`MachineError`, :func:`load_machine`,
:func:`machine_to_dict`, :func:`known_machine_keys`, :func:`write_machine_file`.
"""

from __future__ import annotations

import copy
import math
import os
import re
import sys
import tempfile
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, dataclass, fields, is_dataclass
from functools import lru_cache
from typing import Any, Literal, NamedTuple

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

from agentd.control.errors import InvalidSettings
from agentd.config.machine_settings import (
    BebopDriverSettings,
    DaemonSettings,
    DynamicDriverSettings,
    KinematicDriverSettings,
    LogSettings,
    MachineConfig,
    MavlinkDriverSettings,
    MavsdkDriverSettings,
    RotorpyDriverSettings,
    ZenohSettings,
)

# the mission loader's message helpers, so both file kinds word their errors alike
from agentd.config.mission import (
    _found,
    _parse_override_value,
    _show,
    _suggest,
    _syntax_message,
    is_valid_name,
    known_keys,
    load_mission,
)

__all__ = [
    "DRIVER_SETTINGS",
    "MachineError",
    "known_machine_keys",
    "load_machine",
    "machine_to_dict",
    "write_machine_file",
]

#: Driver name -> its settings dataclass, the keys of the file's ``[driver.<name>]`` table.
#: Adding a driver is one line here (its name must be a valid name and not ``"name"``).
DRIVER_SETTINGS: dict[str, type] = {
    "kinematic": KinematicDriverSettings,
    "dynamic": DynamicDriverSettings,
    "rotorpy": RotorpyDriverSettings,
    "mavlink": MavlinkDriverSettings,
    "mavsdk": MavsdkDriverSettings,
    "bebop": BebopDriverSettings,
}

#: Plain tables of a machine file and their dataclasses (``[agent]`` and ``[driver]`` are special).
_TABLES: dict[str, type] = {"zenoh": ZenohSettings, "daemon": DaemonSettings, "log": LogSettings}
_TOP_ORDER = ("agent", "driver", "zenoh", "daemon", "log")

#: String fields that hold paths, besides those named ``*_file``, ``*_path``, ``*_dir``.
_PATH_FIELDS: dict[type, tuple[str, ...]] = {LogSettings: ("file", "record")}
_PATH_SUFFIXES = ("_file", "_path", "_dir")

_NAME_RULE = "1 to 64 characters out of letters, digits, '_', '-', '.', not starting with '-' or '.'"


# --------------------------------------------------------------------------- errors


class MachineError(ValueError):
    """A machine file (or an override, or ``--id`` / ``--driver``) is wrong.

    ``str()`` is ``"<file>: <key>: <what was expected, what was found>"``; ``key`` is the
    dotted key inside the file (``zenoh.listen``, ``driver.kinematic.tau_s``) or ``""``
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

    def __reduce__(self):  # picklable, like MissionError
        return (type(self), (self.source, self.key, self.message))


# --------------------------------------------------------------------------- schema


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


_REQUIRED: Any = _Required()


@dataclass(frozen=True)
class _Field:
    """One key of a settings table, derived from a dataclass field."""

    name: str  #: key in the file = dataclass field
    kind: str  #: bool | int | float | str | path | choice | strs | floats | vec
    default: Any = _REQUIRED
    choices: tuple[str, ...] = ()
    length: int = 0  #: vec: number of elements
    optional: bool = False  #: the type allows None (= key left out)


@dataclass(frozen=True)
class _Section:
    table: str  #: dotted table name in the file: "zenoh", "driver.kinematic"
    cls: type
    fields: tuple[_Field, ...]

    def field(self, name: str) -> _Field | None:
        return next((f for f in self.fields if f.name == name), None)

    @property
    def names(self) -> list[str]:
        return [f.name for f in self.fields]


def _is_path_field(cls: type, name: str) -> bool:
    return name in _PATH_FIELDS.get(cls, ()) or name.endswith(_PATH_SUFFIXES)


def _field_of(cls: type, f: Any, tp: Any) -> _Field:
    optional = False
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        rest = [a for a in args if a is not type(None)]
        if len(args) != 2 or len(rest) != 1:
            raise TypeError(f"machine loader cannot map {cls.__name__}.{f.name} of type {tp!r}")
        tp, optional = rest[0], True
    if f.default is not MISSING:
        default: Any = f.default
    elif f.default_factory is not MISSING:
        default = f.default_factory()
    else:
        default = _REQUIRED
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is bool:
        return _Field(f.name, "bool", default, optional=optional)
    if tp is int:
        return _Field(f.name, "int", default, optional=optional)
    if tp is float:
        return _Field(f.name, "float", default, optional=optional)
    if tp is str:
        return _Field(f.name, "path" if _is_path_field(cls, f.name) else "str", default, optional=optional)
    if origin is Literal and all(isinstance(a, str) for a in args):
        return _Field(f.name, "choice", default, choices=tuple(args), optional=optional)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis and args[0] in (str, float):
        return _Field(f.name, "strs" if args[0] is str else "floats", default, optional=optional)
    if origin is tuple and args and all(a is float for a in args):
        return _Field(f.name, "vec", default, length=len(args), optional=optional)
    raise TypeError(f"machine loader cannot map {cls.__name__}.{f.name} of type {tp!r}: teach agentd.config.machine about it")


@lru_cache(maxsize=None)
def _section(table: str, cls: type) -> _Section:
    if not is_dataclass(cls):
        raise TypeError(f"settings of [{table}] must be a dataclass, not {cls!r}")
    hints = typing.get_type_hints(cls)
    return _Section(table, cls, tuple(_field_of(cls, f, hints[f.name]) for f in fields(cls)))


def _driver_sections() -> dict[str, _Section]:
    out = {}
    for name, cls in DRIVER_SETTINGS.items():
        if not is_valid_name(name) or name == "name":
            raise TypeError(f"DRIVER_SETTINGS: {name!r} cannot be a driver name")
        out[name] = _section(f"driver.{name}", cls)
    return out


def _sections() -> dict[str, _Section]:
    """Every settings table of a machine file, by dotted name, in file order."""
    out = {f"driver.{n}": s for n, s in _driver_sections().items()}
    out.update({t: _section(t, cls) for t, cls in _TABLES.items()})
    return out


def _node(path: tuple[str, ...]) -> tuple[list[str], list[str]] | None:
    """(keys, tables) allowed at a table path of the file, or None if it is no table."""
    if path == ():
        return ["mission"], list(_TOP_ORDER)
    if path == ("agent",):
        return ["id"], []
    if path == ("driver",):
        return ["name"], list(DRIVER_SETTINGS)
    sec = _sections().get(".".join(path))
    return (sec.names, []) if sec is not None else None


def known_machine_keys() -> list[str]:
    """Every key a machine file may hold, dotted (``zenoh.listen``, ``driver.kinematic.tau_s``),
    in file order."""
    out: list[str] = []

    def walk(path: tuple[str, ...]) -> None:
        keys, tables = _node(path)  # type: ignore[misc]
        out.extend(".".join((*path, k)) for k in keys)
        for t in tables:
            walk((*path, t))

    walk(())
    return out


def _tables_with_key(name: str) -> list[str]:
    out = []
    for k in known_machine_keys():
        table, _, leaf = k.rpartition(".")
        if leaf == name:
            out.append(f"[{table}]" if table else "the top level")
    return out


def _mission_tables() -> set[str]:
    return {re.split(r"[.\[]", k, maxsplit=1)[0] for k in known_keys()} - {"mission"}


# --------------------------------------------------------------------------- values


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _finite_float(v: Any) -> float | None:
    """``float(v)`` for a finite number, else None."""
    if not _is_number(v):
        return None
    try:
        x = float(v)
    except OverflowError:
        return None
    return x if math.isfinite(x) else None


def _resolve(p: str, base_dir: str) -> str:
    return os.path.abspath(os.path.join(base_dir, os.path.expanduser(p)))


def _convert(v: Any, f: _Field, src: str, where: str, base_dir: str) -> Any:
    kind = f.kind
    if kind == "bool":
        if isinstance(v, bool):
            return v
        raise MachineError(src, where, f"expected a boolean (true or false), {_found(v)}")
    if kind == "int":
        if isinstance(v, int) and not isinstance(v, bool):
            if not -(2**63) <= v < 2**63:  # TOML integers are 64-bit; tomllib reads any size
                raise MachineError(src, where, f"expected an integer in 64-bit range, found one of {len(str(abs(v))) if v.bit_length() < 14000 else 'thousands of'} digits")
            return v
        hint = f" (write {int(v)} without a decimal point)" if isinstance(v, float) and v.is_integer() else ""
        raise MachineError(src, where, f"expected an integer, {_found(v)}{hint}")
    if kind == "float":
        x = _finite_float(v)
        if x is None:
            what = "a finite number" if _is_number(v) else "a number"
            raise MachineError(src, where, f"expected {what}, {_found(v)}")
        return x
    if kind in ("str", "path", "choice"):
        if not isinstance(v, str):
            raise MachineError(src, where, f"expected a string, {_found(v)}")
        if kind == "choice" and v not in f.choices:
            allowed = ", ".join(repr(c) for c in f.choices)
            raise MachineError(src, where, f"expected one of {allowed}, found {_show(v)}{_suggest(v, f.choices)}")
        if kind == "path":
            if "\0" in v:
                raise MachineError(src, where, "expected a path, found a string with a NUL character")
            return _resolve(v, base_dir) if v else v
        return v
    if kind in ("strs", "floats", "vec"):
        elem = "strings" if kind == "strs" else "finite numbers"
        what = f"an array of {f.length} {elem}" if kind == "vec" else f"an array of {elem}"
        if not isinstance(v, (list, tuple)):
            hint = f' (write [{_show(v)}] for one entry)' if kind == "strs" and isinstance(v, str) else ""
            raise MachineError(src, where, f"expected {what}, {_found(v)}{hint}")
        if kind == "vec" and len(v) != f.length:
            raise MachineError(src, where, f"expected {what}, found an array of {len(v)} elements {_show(v)}")
        out = []
        for i, c in enumerate(v):
            if kind == "strs":
                if not isinstance(c, str):
                    raise MachineError(src, where, f"expected {what}, found {_show(v)}: element {i} is not a string")
                out.append(c)
            else:
                x = _finite_float(c)
                if x is None:
                    why = "not finite" if _is_number(c) else "not a number"
                    raise MachineError(src, where, f"expected {what}, found {_show(v)}: element {i} is {why}")
                out.append(x)
        return tuple(out)
    raise AssertionError(kind)  # pragma: no cover


def _expected_of(f: _Field) -> str:
    return {
        "bool": "true or false",
        "int": "an integer",
        "float": "a number",
        "str": "a string",
        "path": "a path",
        "choice": "one of " + ", ".join(repr(c) for c in f.choices),
        "strs": "an array of strings",
        "floats": "an array of numbers",
        "vec": f"an array of {f.length} numbers",
    }[f.kind]


# --------------------------------------------------------------------------- tables


def _as_table(v: Any, src: str, where: str) -> Mapping[str, Any]:
    if isinstance(v, Mapping):
        return v
    raise MachineError(src, where, f"expected a table ([{where}]), {_found(v)}")


def _unknown(name: Any, allowed: list[str], src: str, prefix: str, value: Any, known_text: str = "") -> MachineError:
    where = f"{prefix}{name}" if name != "" else f'{prefix}""'  # an empty key would vanish from the text
    what = "table" if isinstance(value, Mapping) else "key"
    hint = _suggest(name, allowed)
    elsewhere = _tables_with_key(name) if isinstance(name, str) else []
    if elsewhere:
        belongs = " or ".join(elsewhere)
        hint = f"{hint} ({name!r} is a key of {belongs})" if hint else f"; {name!r} belongs in {belongs}"
    return MachineError(src, where, f"unknown {what}{hint} (known here: {known_text or ', '.join(allowed)})")


def _settings(sec: _Section, raw: Any, src: str, base_dir: str) -> Any:
    t = _as_table(raw, src, sec.table)
    prefix = sec.table + "."
    for name in t:
        if sec.field(name) is None:
            raise _unknown(name, sec.names, src, prefix, t[name])
    kw: dict[str, Any] = {}
    for f in sec.fields:
        where = prefix + f.name
        if f.name in t:
            kw[f.name] = _convert(t[f.name], f, src, where, base_dir)
        elif f.default is _REQUIRED:
            raise MachineError(src, where, f"required key is missing; expected {_expected_of(f)}")
    try:
        return sec.cls(**kw)
    except InvalidSettings as e:
        key = e.field if e.field.startswith(prefix) or e.field == sec.table else prefix + e.field if e.field in sec.names else e.field
        raise MachineError(src, key, e.message) from None
    except (TypeError, ValueError) as e:  # defensive: a settings class that validates badly
        raise MachineError(src, sec.table, f"invalid settings: {e}") from None


class _Parsed(NamedTuple):
    mission_path: str  #: resolved
    mission_given: str  #: as written
    agent_id: str | None
    driver: str
    driver_settings: dict[str, Any]
    zenoh: ZenohSettings
    daemon: DaemonSettings
    log: LogSettings


def _parse(data: Any, src: str, base_dir: str, *, driver_arg: str | None = None) -> _Parsed:
    """Check everything a machine file says short of loading its mission."""
    if not isinstance(data, Mapping):
        raise MachineError(src, "", f"expected a table of machine tables, {_found(data)}")
    keys, tables = _node(())  # type: ignore[misc]
    allowed = keys + tables
    mission_tables = _mission_tables()
    for name, value in data.items():
        if name in allowed:
            continue
        if name in mission_tables and not (name == "agents" and isinstance(value, Mapping)):
            raise MachineError(
                src, name,
                f"unknown table: [{name}] belongs in a mission file, and this file looks like one; a machine file "
                'names its mission with mission = "path/to/mission.toml"',
            )
        raise _unknown(name, allowed, src, "", value)

    if "mission" not in data:
        raise MachineError(src, "mission", 'required key is missing: the path of the mission file, like mission = "../missions/formation-4-post.toml"')
    m = data["mission"]
    if isinstance(m, Mapping):
        raise MachineError(
            src, "mission",
            'expected a string: the path of the mission file, found a table ([mission] belongs in a mission file; '
            'a machine file names its mission with mission = "path/to/mission.toml")',
        )
    if not isinstance(m, str) or not m or "\0" in m:
        raise MachineError(src, "mission", f"expected the path of the mission file (a non-empty string), {_found(m)}")
    mission_path = _resolve(m, base_dir)

    agent_id = None
    at = _as_table(data.get("agent", {}), src, "agent")
    for name in at:
        if name != "id":
            raise _unknown(name, ["id"], src, "agent.", at[name])
    if "id" in at:
        agent_id = at["id"]
        if not isinstance(agent_id, str):
            raise MachineError(src, "agent.id", f"expected a string, {_found(agent_id)}")
        if not is_valid_name(agent_id):
            raise MachineError(src, "agent.id", f"expected {_NAME_RULE}, found {_show(agent_id)}")

    drivers = _driver_sections()
    known_drivers = ", ".join(sorted(drivers))
    dt = _as_table(data.get("driver", {}), src, "driver")
    for name, value in dt.items():
        if name == "name" or name in drivers:
            continue
        if isinstance(value, Mapping):
            raise MachineError(
                src, f"driver.{name}",
                f"unknown driver {name!r}{_suggest(name, drivers)}: a [driver.<name>] table holds the settings of a "
                f"known driver (known drivers: {known_drivers})",
            )
        raise _unknown(name, ["name"], src, "driver.", value, f"name, and one [driver.<name>] table per driver: {known_drivers}")
    file_driver = dt.get("name", "kinematic")
    if not isinstance(file_driver, str):
        raise MachineError(src, "driver.name", f"expected a string, {_found(file_driver)}")
    if driver_arg is not None and not isinstance(driver_arg, str):
        raise MachineError(src, "driver.name", f"expected a driver name (from --driver), {_found(driver_arg)}")
    driver = file_driver if driver_arg is None else driver_arg
    if driver not in drivers:
        origin = "" if driver_arg is None else " (from --driver)"
        raise MachineError(src, "driver.name", f"unknown driver {_show(driver)}{origin}; known drivers: {known_drivers}{_suggest(driver, drivers)}")

    driver_settings: dict[str, Any] = {}
    for name, value in dt.items():
        if name != "name":
            driver_settings[name] = _settings(drivers[name], value, src, base_dir)
    if driver not in driver_settings:
        driver_settings[driver] = _settings(drivers[driver], {}, src, base_dir)

    secs = {t: _section(t, cls) for t, cls in _TABLES.items()}
    zenoh = _settings(secs["zenoh"], data.get("zenoh", {}), src, base_dir)
    daemon = _settings(secs["daemon"], data.get("daemon", {}), src, base_dir)
    log = _settings(secs["log"], data.get("log", {}), src, base_dir)
    for key in ("listen", "connect"):
        seen: set[str] = set()
        for ep in getattr(zenoh, key):
            if ep in seen:
                raise MachineError(src, f"zenoh.{key}", f"lists {ep!r} twice")
            seen.add(ep)
    for ep in zenoh.connect:
        if ep in zenoh.listen:
            raise MachineError(src, "zenoh.connect", f"{ep!r} is also in zenoh.listen: a daemon cannot connect to itself")
    return _Parsed(mission_path, m, agent_id, driver, driver_settings, zenoh, daemon, log)


# --------------------------------------------------------------------------- overrides


def _apply_overrides(data: Mapping[str, Any], overrides: Sequence[str], src: str) -> dict[str, Any]:
    """``dotted.key=value`` overrides applied to a copy of the raw file data."""
    out = copy.deepcopy(dict(data))
    for ov in overrides:
        if not isinstance(ov, str) or "=" not in ov:
            raise MachineError(src, str(ov), 'override: expected dotted.key=value (like daemon.start=now or zenoh.listen=["tcp/127.0.0.1:7451"])')
        key, _, text = ov.partition("=")
        key = key.strip()
        parts = [p.strip() for p in key.split(".")]
        if not key or any(not p for p in parts):
            raise MachineError(src, key, f"override {ov!r}: expected dotted.key=value (like daemon.start=now)")
        path: tuple[str, ...] = ()
        for i, p in enumerate(parts):
            allowed = _node(path)
            if allowed is None:
                raise MachineError(src, key, f"override {ov!r}: {'.'.join(path)} is a value, not a table")
            keys, tables = allowed
            if p not in keys and p not in tables:
                if path == ("driver",) and i + 1 < len(parts):
                    raise MachineError(
                        src, key,
                        f"override {ov!r}: unknown driver {p!r}{_suggest(p, tables)} (known drivers: {', '.join(sorted(tables))})",
                    )
                where = "the top level" if not path else f"[{'.'.join(path)}]"
                raise MachineError(
                    src, key, f"override {ov!r}: unknown key {p!r} in {where}{_suggest(p, keys + tables)} (known: {', '.join(keys + tables)})"
                )
            path = (*path, p)
        node: Any = out
        for depth, p in enumerate(path[:-1]):
            child = node.setdefault(p, {})
            if not isinstance(child, dict):
                raise MachineError(src, ".".join(path[: depth + 1]), f"override {ov!r}: expected a table here, {_found(child)}")
            node = child
        node[path[-1]] = _parse_override_value(text.strip())
    return out


def _annotate(e: MachineError, overrides: Sequence[str]) -> MachineError:
    for ov in overrides:
        if isinstance(ov, str) and "=" in ov:
            k = ".".join(p.strip() for p in ov.partition("=")[0].strip().split("."))
            if e.key == k or e.key.startswith(k + "."):
                return MachineError(e.source, e.key, f"{e.message} (set by override {ov!r})")
    return e


# --------------------------------------------------------------------------- entry points


def _read(src: str) -> dict[str, Any]:
    try:
        with open(src, "rb") as f:
            raw_bytes = f.read()
    except FileNotFoundError:
        raise MachineError(src, "", "no such machine file") from None
    except IsADirectoryError:
        raise MachineError(src, "", "is a directory, not a machine file") from None
    except (OSError, ValueError) as e:  # ValueError: a NUL in the path
        raise MachineError(src, "", f"cannot read the machine file: {getattr(e, 'strerror', None) or e}") from None
    try:
        text = raw_bytes.decode("utf-8")
    except UnicodeDecodeError as e:
        raise MachineError(src, "", f"not UTF-8 text (byte {e.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise MachineError(src, "", _syntax_message(e, text)) from None
    except RecursionError:
        raise MachineError(src, "", "TOML nested too deeply") from None
    except ValueError as e:  # tomllib's own limits, e.g. an integer of more than 4300 digits
        raise MachineError(src, "", f"not readable TOML: {e}") from None


def load_machine(
    path: str | os.PathLike[str],
    *,
    agent_id: str | None = None,
    driver: str | None = None,
    overrides: Sequence[str] = (),
    mission_overrides: Sequence[str] = (),
) -> MachineConfig:
    """Read, override and validate a machine file and the mission it names.

    ``agent_id`` and ``driver`` (the command line's ``--id`` and ``--driver``) win over
    ``agent.id`` and ``driver.name`` of the file and over ``overrides``. ``overrides`` are
    ``dotted.key=value`` strings for machine keys (``daemon.start=now``,
    ``zenoh.listen=["tcp/127.0.0.1:7000"]``, ``driver.kinematic.tau_s=0.1``), applied to the
    file's data before it is checked; values are TOML values or else bare strings; a
    relative path set this way is relative to the machine file's directory, like one in
    the file. ``mission_overrides`` are passed to :func:`agentd.config.mission.load_mission`.

    Raises :class:`MachineError` for the machine file (and a mission path that leads
    nowhere) and :class:`agentd.config.mission.MissionError` for the mission's contents; nothing else.
    """
    if not isinstance(path, (str, os.PathLike)):
        raise MachineError(str(path), "", f"expected the path of a machine file, {_found(path)}")
    src = os.fspath(path)
    if isinstance(src, bytes):
        src = os.fsdecode(src)
    overrides = () if overrides is None else (overrides,) if isinstance(overrides, str) else tuple(overrides)
    if mission_overrides is None:
        mission_overrides = ()
    elif isinstance(mission_overrides, str):
        mission_overrides = (mission_overrides,)
    data = _read(src)
    base_dir = os.path.dirname(os.path.abspath(src))
    raw = _apply_overrides(data, overrides, src)  # its errors quote the override already
    try:
        parsed = _parse(raw, src, base_dir, driver_arg=driver)
    except MachineError as e:
        raise _annotate(e, overrides) from None

    if agent_id is not None:
        if not isinstance(agent_id, str):
            raise MachineError(src, "agent.id", f"expected an agent id (from --id), {_found(agent_id)}")
        if not is_valid_name(agent_id):
            raise MachineError(src, "agent.id", f"expected {_NAME_RULE}, found {_show(agent_id)} (from --id)")
    chosen = agent_id if agent_id is not None else parsed.agent_id
    origin = " (from --id)" if agent_id is not None else ""

    mp = parsed.mission_path
    relative = "" if os.path.isabs(os.path.expanduser(parsed.mission_given)) else f" ({parsed.mission_given!r} relative to this file's directory)"
    if not os.path.exists(mp):
        raise _annotate(MachineError(src, "mission", f"no such mission file {mp}{relative}"), overrides)
    if os.path.isdir(mp):
        raise _annotate(MachineError(src, "mission", f"{mp}{relative} is a directory, not a mission file"), overrides)
    mission = load_mission(mp, mission_overrides)  # a MissionError names the mission file

    ids = ", ".join(mission.ids)
    if chosen is None:
        raise MachineError(src, "agent.id", f"required key is missing: the agent this machine flies, one of {ids} (set id in [agent] or give --id)")
    if chosen not in mission.ids:
        err = MachineError(
            src, "agent.id",
            f"{chosen!r}{origin} is not an agent id of the mission {mission.source} (ids: {ids}){_suggest(chosen, mission.ids)}",
        )
        raise err if agent_id is not None else _annotate(err, overrides)
    T = mission.mpc.controller.T
    if parsed.daemon.tick_offset_s >= T:
        raise _annotate(
            MachineError(src, "daemon.tick_offset_s", f"must be < the mission's controller.T ({T} s); got {parsed.daemon.tick_offset_s}"),
            overrides,
        )
    return MachineConfig(
        agent_id=chosen,
        mission=mission,
        driver=parsed.driver,
        driver_settings=parsed.driver_settings,
        zenoh=parsed.zenoh,
        daemon=parsed.daemon,
        log=parsed.log,
        source=src,
    )


def _jsonable(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return [_jsonable(c) for c in v]
    return v


def _obj_dict(obj: Any) -> dict[str, Any]:
    return {f.name: _jsonable(getattr(obj, f.name)) for f in fields(obj)}


def machine_to_dict(cfg: MachineConfig) -> dict[str, Any]:
    """The resolved machine file as plain JSON-able data, in the file's layout.

    Every key is present with its resolved value (defaults filled in, paths absolute,
    ``mission`` the path of the mission file that was loaded); tuples become lists; an
    unset optional value (``driver.kinematic.start_m``) is ``None``. ``source`` and the
    mission's contents are not included (use :func:`agentd.config.mission.mission_to_dict` on
    ``cfg.mission`` for those).
    """
    driver: dict[str, Any] = {"name": cfg.driver}
    for name, s in cfg.driver_settings.items():
        driver[name] = _obj_dict(s)
    return {
        "mission": getattr(cfg.mission, "source", None),
        "agent": {"id": cfg.agent_id},
        "driver": driver,
        "zenoh": _obj_dict(cfg.zenoh),
        "daemon": _obj_dict(cfg.daemon),
        "log": _obj_dict(cfg.log),
    }


# --------------------------------------------------------------------------- writing


class _Unwritable(Exception):
    def __init__(self, key: str, message: str):
        super().__init__(message)
        self.key = key
        self.message = message


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_ESCAPES = {"\\": "\\\\", '"': '\\"', "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}
_I64 = 2**63


def _toml_string(s: str, key: str) -> str:
    out = []
    for ch in s:
        o = ord(ch)
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif o < 0x20 or o == 0x7F:
            out.append(f"\\u{o:04X}")
        elif 0xD800 <= o <= 0xDFFF:
            raise _Unwritable(key, f"cannot write a string with a lone surrogate (U+{o:04X})")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_key(k: Any, where: str) -> str:
    if not isinstance(k, str):
        raise _Unwritable(where, f"table keys must be strings, found {_show(k)}")
    return k if _BARE_KEY.fullmatch(k) else _toml_string(k, where)


def _toml_value(v: Any, key: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        if not -_I64 <= v < _I64:
            raise _Unwritable(key, f"integer {_show(v)} is outside TOML's 64-bit range")
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # the shortest text that reads back as the same float; always has "." or "e"
    if isinstance(v, str):
        return _toml_string(v, key)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(c, key) for c in v) + "]"
    raise _Unwritable(key, f"cannot write a value of type {type(v).__name__} ({_show(v)})")


def _toml_text(data: Mapping[str, Any], header: str = "") -> str:
    """TOML text for nested tables of str / bool / int / float / arrays of those.

    Keys whose value is None are left out (TOML has no null). Scalars of a table come
    before its sub-tables; a table with no scalars gets a header only if it has no
    sub-tables either (so an empty table is kept)."""
    header = "".join(c if c == "\n" or (ord(c) >= 0x20 and ord(c) != 0x7F) else " " for c in header)
    lines = [f"# {ln}".rstrip() for ln in header.split("\n")] if header else []

    def scalars_of(t: Mapping[str, Any], prefix: str) -> tuple[list[str], list[tuple[str, Mapping[str, Any]]]]:
        rows, subs = [], []
        for k, v in t.items():
            where = f"{prefix}{k}"
            if v is None:
                continue
            if isinstance(v, Mapping):
                subs.append((k, v))
            else:
                rows.append(f"{_toml_key(k, where)} = {_toml_value(v, where)}")
        return rows, subs

    def table(path: tuple[str, ...], t: Mapping[str, Any]) -> None:
        dotted = ".".join(path)
        rows, subs = scalars_of(t, dotted + ".")
        if rows or not subs:
            if lines:
                lines.append("")
            lines.append("[" + ".".join(_toml_key(p, dotted) for p in path) + "]")
            lines.extend(rows)
        for k, v in subs:
            table((*path, k), v)

    rows, subs = scalars_of(data, "")
    if rows and lines:
        lines.append("")
    lines.extend(rows)
    for k, v in subs:
        table((k,), v)
    return "\n".join(lines) + "\n"


def _absolute_paths(t: Any, sec: _Section | None) -> Any:
    """A copy of a table given to write_machine_file with relative path values made absolute
    (from the current directory)."""
    if not isinstance(t, Mapping) or sec is None:
        return t
    out = dict(t)
    for f in sec.fields:
        v = out.get(f.name)
        if f.kind == "path" and isinstance(v, str) and v and "\0" not in v:
            out[f.name] = _resolve(v, os.getcwd())
        elif isinstance(v, tuple):
            out[f.name] = list(v)
    return out


def write_machine_file(
    path: str | os.PathLike[str],
    *,
    mission_path: str | os.PathLike[str],
    agent_id: str,
    driver: str = "kinematic",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    mode: str = "peer",
    zenoh: Mapping[str, Any] | None = None,
    daemon: Mapping[str, Any] | None = None,
    log: Mapping[str, Any] | None = None,
    driver_tables: Mapping[str, Mapping[str, Any]] | None = None,
) -> None:
    """Write a machine file that :func:`load_machine` reads back to these settings.

    ``daemon``, ``log``, ``zenoh`` (the ``[zenoh]`` keys other than mode, listen and
    connect) and ``driver_tables`` (driver name -> its ``[driver.<name>]`` keys) hold keys
    of the file with their values (tuples allowed, None left out). Relative paths given
    here (``mission_path``, ``log.file``, a driver's ``*_file``) are taken from the current
    directory and written absolute, so the file works wherever it is put.

    Everything but the mission's contents is checked first (the mission file need not
    exist yet, so ``agent_id`` is only checked to be a valid id): a bad value raises
    :class:`MachineError` naming ``path`` and the key, and nothing is written. The file is
    replaced atomically; I/O problems raise :class:`OSError`.
    """
    src = os.fspath(path)
    if not isinstance(mission_path, (str, os.PathLike)):
        raise MachineError(src, "mission", f"expected the path of the mission file, {_found(mission_path)}")
    for name, seq in (("listen", listen), ("connect", connect)):
        if isinstance(seq, str) or not isinstance(seq, Sequence):
            raise MachineError(src, f"zenoh.{name}", f"expected a list of endpoints, {_found(seq)}")
    for name, t in (("zenoh", zenoh), ("daemon", daemon), ("log", log), ("driver", driver_tables)):
        if t is not None and not isinstance(t, Mapping):
            raise MachineError(src, name, f"expected a dict of [{name}] keys, {_found(t)}")
    zen = dict(zenoh or {})
    for k in ("mode", "listen", "connect"):
        if k in zen:
            raise MachineError(src, f"zenoh.{k}", f"give {k} as the {k}= argument, not in zenoh=")
    secs = _sections()
    mission_text = os.fspath(mission_path)
    data: dict[str, Any] = {
        "mission": _resolve(mission_text, os.getcwd()) if isinstance(mission_text, str) and mission_text else mission_text,
        "agent": {"id": agent_id},
        "driver": {"name": driver},
    }
    for name, t in (driver_tables or {}).items():
        data["driver"][name] = _absolute_paths(t, secs.get(f"driver.{name}"))
    data["zenoh"] = _absolute_paths({"mode": mode, "listen": list(listen), "connect": list(connect), **zen}, secs["zenoh"])
    for name, t in (("daemon", daemon), ("log", log)):
        if t is not None:
            data[name] = _absolute_paths(t, secs[name])
    shown = agent_id if is_valid_name(agent_id) else "?"
    header = f"Machine file of agent {shown} (written by agentd.config.machine.write_machine_file)."
    try:
        text = _toml_text(data, header)
    except _Unwritable as e:
        raise MachineError(src, e.key, e.message) from None
    reread = tomllib.loads(text)  # the emitter's own output; a failure here is a bug in it
    base_dir = os.path.dirname(os.path.abspath(src))
    parsed = _parse(reread, src, base_dir)
    if parsed.agent_id is None:
        raise MachineError(src, "agent.id", f"expected an agent id, {_found(agent_id)}")
    directory = os.path.dirname(os.path.abspath(src))
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".machine-", suffix=".toml.tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
        os.replace(tmp, src)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
