"""Machine files: one TOML file per daemon says what this machine flies and how.

A machine file names the mission file of the fleet (``mission = "path"``), the agent this
machine flies (``[agent]``), its driver (``[driver]`` and one ``[driver.<name>]`` table of
settings per driver), how its Zenoh session meets the others (``[zenoh]``), the daemon's
policies (``[daemon]``) and its log (``[log]``). :func:`load_machine` reads one into a
:class:`agentd.config.machine_settings.MachineConfig`.

Strict like mission files (:mod:`agentd.config.schema`): every problem is a
:class:`MachineError` naming the file, the dotted key (``zenoh.listen``,
``driver.kinematic.tau_s``) and what was expected. A problem inside the included mission
stays a :class:`agentd.config.mission.MissionError` naming the mission file.

The ``[driver.<name>]`` tables are the settings classes of the drivers (``Driver.settings_class``).
This package sits below :mod:`drivers` and imports none of them: it asks the driver registry
(:mod:`drivers.base`) by name at run time, and the registry imports only the drivers a file
names (every driver only to list them, or to word an error). Relative paths (``mission`` and
every key of type path) are resolved against the machine file's directory; ``~`` is expanded.

Public API: :class:`MachineError`, :func:`load_machine`, :func:`machine_to_dict`,
:func:`known_machine_keys`, :func:`write_machine_file`, :func:`machine_file_class`.
"""

from __future__ import annotations

import functools
import importlib
import os
import tempfile
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Optional

from pydantic import AfterValidator, Field, Strict

from agentd.config import schema
from agentd.config.machine_settings import DaemonSettings, LogSettings, MachineConfig, ZenohSettings
from agentd.config.mission import known_keys, load_mission
from agentd.config.schema import NAME_RULE, Name, is_valid_name
from agentd.config.schema import Unwritable as _Unwritable  # noqa: F401  (the writer's error, by its old name)
from agentd.config.schema import toml_text as _toml_text
from agentd.control.keys import Kind, Str, entries, found, key, settings, show, suggest, unknown

__all__ = ["MachineError", "known_machine_keys", "load_machine", "machine_file_class", "machine_to_dict", "write_machine_file"]


class MachineError(schema.ConfigError):
    """A machine file (or an override, or ``--id`` / ``--driver``) is wrong:
    ``"<file>: <key>: <what was expected, what was found>"``."""

    EXAMPLE = 'daemon.start=now or zenoh.listen=["tcp/127.0.0.1:7451"]'


def _registry() -> Any:
    """The driver registry, asked by name (config is a layer below the drivers)."""
    return importlib.import_module("drivers.base")


@settings("agent")
class AgentTable:
    """Table ``[agent]``: the agent this machine flies."""

    id: Optional[Name] = key(None, doc="an id of the mission (--id wins)")


MissionPath = Annotated[str, Strict(), Field(min_length=1), AfterValidator(schema.resolve),
                        Kind("path", "the path of the mission file (a non-empty string), "
                                     "like mission = \"../missions/formation-4-post.toml\"")]


@functools.lru_cache(maxsize=None)
def _file_class(names: tuple[str, ...]) -> type:
    ns: dict[str, Any] = {"__annotations__": {"name": Str}, "__doc__": "Table ``[driver]``: the driver this machine flies.",
                          "name": key("kinematic", doc="the driver this machine flies (--driver wins)")}
    for i, n in enumerate(names):
        cls = _registry().settings_class(n)
        if n == "name" or not is_valid_name(n) or not hasattr(cls, "TABLE"):
            raise TypeError(f"driver {n!r}: {'cannot be a driver name' if n == 'name' or not is_valid_name(n) else ''}"
                            f"{'' if hasattr(cls, 'TABLE') else 'its settings_class must be made with agentd.control.keys.settings'}")
        ns["__annotations__"][f"d{i}"] = Optional[cls]
        ns[f"d{i}"] = Field(None, alias=n)
    drivers = settings("driver")(type("DriverTable", (), ns))
    return settings()(type("MachineFile", (), {
        "__annotations__": {"mission": MissionPath, "agent": AgentTable, "driver": drivers, "zenoh": ZenohSettings,
                            "daemon": DaemonSettings, "log": LogSettings},
        "mission": key(doc="the mission file of the fleet"), "agent": key(factory=AgentTable), "driver": key(factory=drivers),
        "zenoh": key(factory=ZenohSettings), "daemon": key(factory=DaemonSettings), "log": key(factory=LogSettings)}))


def machine_file_class(names: Sequence[str] | None = None) -> type:
    """The class of a machine file whose ``[driver.<name>]`` tables are those of ``names``
    (default: every known driver)."""
    return _file_class(tuple(dict.fromkeys(_registry().known_drivers() if names is None else names)))


def known_machine_keys() -> list[str]:
    """Every key a machine file may hold, dotted (``zenoh.listen``, ``driver.kinematic.tau_s``), in file order."""
    return schema.known_keys(machine_file_class())


def _known() -> str:
    return ", ".join(_registry().known_drivers())


def _drivers_in(data: Any, src: str, overrides: Sequence[str] = ()) -> list[str]:
    """The drivers a raw file (and its overrides) names; a MachineError for an unknown one."""
    dt = data.get("driver", {}) if isinstance(data, Mapping) else {}
    names = [n for n, v in dt.items() if n != "name"] if isinstance(dt, Mapping) else []
    for n in names:
        if _registry().settings_class(n) is None:
            if isinstance(dt[n], Mapping):
                raise MachineError(src, f"driver.{n}", f"unknown driver {n!r}{suggest(n, _registry().known_drivers())}: a "
                                                       f"[driver.<name>] table holds the settings of a known driver (known drivers: {_known()})")
            table = next(e.table for e in entries(machine_file_class([])) if e.key == "driver")
            raise MachineError(src, schema.dotted(["driver", n]), unknown(
                table, n, dt[n], machine_file_class(), f"name, and one [driver.<name>] table per driver: {_known()}"))
    for k, ov in schema.override_keys(overrides):
        parts = k.split(".")
        if len(parts) > 2 and parts[0] == "driver" and _registry().settings_class(parts[1]) is None:
            raise MachineError(src, k, f"override {ov!r}: unknown driver {parts[1]!r}{suggest(parts[1], _registry().known_drivers())} "
                                       f"(known drivers: {_known()})")
        names += parts[1:2] if len(parts) > 2 and parts[0] == "driver" else []
    return names


def _parse(data: Any, src: str, base_dir: str, driver_arg: Any = None) -> tuple[Any, str, dict[str, Any]]:
    """Check everything a machine file says short of loading its mission: (the file, the driver, its settings by name)."""
    if not isinstance(data, Mapping):
        raise MachineError(src, "", f"expected a table of machine tables, {found(data)}")
    mission_tables = {k.split(".")[0].split("[")[0] for k in known_keys()} - {"mission"}
    for name, value in data.items():
        if name in mission_tables and not (name == "agents" and isinstance(value, Mapping)):
            raise MachineError(src, name, f"unknown table: [{name}] belongs in a mission file, and this file looks like one; a "
                                          'machine file names its mission with mission = "path/to/mission.toml"')
    if isinstance(data.get("mission"), Mapping):
        raise MachineError(src, "mission", "expected a string: the path of the mission file, found a table ([mission] belongs in a "
                                           'mission file; a machine file names its mission with mission = "path/to/mission.toml")')
    names = _drivers_in(data, src)
    dt = data.get("driver", {})
    if not isinstance(dt, Mapping):
        raise MachineError(src, "driver", f"expected a table ([driver]), {found(dt)}")
    driver = dt.get("name", "kinematic") if driver_arg is None else driver_arg
    if not isinstance(driver, str):
        raise MachineError(src, "driver.name", f"expected {'a string' if driver_arg is None else 'a driver name (from --driver)'}, "
                                               f"{found(driver)}")
    if _registry().settings_class(driver) is None:
        origin = "" if driver_arg is None else " (from --driver)"
        raise MachineError(src, "driver.name", f"unknown driver {show(driver)}{origin}; known drivers: {_known()}"
                                               f"{suggest(driver, _registry().known_drivers())}")
    f = schema.validate(machine_file_class([*names, driver]), data, src, MachineError, context={"base_dir": base_dir},
                        root=machine_file_class)
    by_name = {e.key: getattr(f.driver, e.name) for e in entries(type(f.driver)) if e.key != "name"}
    settings_of = {n: s for n, s in by_name.items() if n in names}
    settings_of.setdefault(driver, _registry().settings_class(driver)())
    return f, driver, settings_of


def _overridden(data: Mapping[str, Any], overrides: Sequence[str], src: str) -> dict:
    return schema.apply_overrides(data, overrides, src, machine_file_class(_drivers_in(data, src, overrides)), MachineError)


def load_machine(path: str | os.PathLike[str], *, agent_id: str | None = None, driver: str | None = None,
                 overrides: Sequence[str] = (), mission_overrides: Sequence[str] = ()) -> MachineConfig:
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
        raise MachineError(str(path), "", f"expected the path of a machine file, {found(path)}")
    src = os.fspath(path)
    src = os.fsdecode(src) if isinstance(src, bytes) else src
    overrides = () if overrides is None else (overrides,) if isinstance(overrides, str) else tuple(overrides)
    mission_overrides = () if mission_overrides is None else (mission_overrides,) if isinstance(mission_overrides, str) else mission_overrides
    base_dir = os.path.dirname(os.path.abspath(src))
    raw = _overridden(schema.read_toml(src, MachineError, "machine file"), overrides, src)  # its errors quote the override already
    try:
        f, drv, driver_settings = _parse(raw, src, base_dir, driver_arg=driver)
    except MachineError as e:
        raise schema.annotate(e, overrides) from None
    if agent_id is not None and not isinstance(agent_id, str):
        raise MachineError(src, "agent.id", f"expected an agent id (from --id), {found(agent_id)}")
    if agent_id is not None and not is_valid_name(agent_id):
        raise MachineError(src, "agent.id", f"expected {NAME_RULE}, found {show(agent_id)} (from --id)")
    try:
        if not os.path.exists(f.mission) or os.path.isdir(f.mission):
            given = raw["mission"]
            rel = "" if os.path.isabs(os.path.expanduser(given)) else f" ({given!r} relative to this file's directory)"
            what = f"no such mission file {f.mission}{rel}" if not os.path.exists(f.mission) else \
                f"{f.mission}{rel} is a directory, not a mission file"
            raise MachineError(src, "mission", what)
    except MachineError as e:
        raise schema.annotate(e, overrides) from None
    mission = load_mission(f.mission, mission_overrides)  # a MissionError names the mission file
    chosen, ids = agent_id if agent_id is not None else f.agent.id, ", ".join(mission.ids)
    if chosen is None:
        raise MachineError(src, "agent.id", f"required key is missing: the agent this machine flies, one of {ids} (set id in [agent] "
                                            "or give --id)")
    if chosen not in mission.ids:
        e = MachineError(src, "agent.id", f"{chosen!r}{' (from --id)' if agent_id is not None else ''} is not an agent id of the "
                                          f"mission {mission.source} (ids: {ids}){suggest(chosen, mission.ids)}")
        raise e if agent_id is not None else schema.annotate(e, overrides)
    T = mission.mpc.controller.T
    if f.daemon.tick_offset_s >= T:
        raise schema.annotate(MachineError(src, "daemon.tick_offset_s", f"must be < the mission's controller.T ({T} s); got "
                                                                        f"{f.daemon.tick_offset_s}"), overrides)
    return MachineConfig(chosen, mission, drv, driver_settings, f.zenoh, f.daemon, f.log, src)


def machine_to_dict(cfg: MachineConfig) -> dict[str, Any]:
    """The resolved machine file as plain JSON-able data, in the file's layout.

    Every key is present with its resolved value (defaults filled in, paths absolute,
    ``mission`` the path of the mission file that was loaded); tuples become lists; an
    unset optional value (``driver.kinematic.start_m``) is ``None``. ``source`` and the
    mission's contents are not included (use :func:`agentd.config.mission.mission_to_dict` on
    ``cfg.mission`` for those).
    """
    return {"mission": getattr(cfg.mission, "source", None), "agent": {"id": cfg.agent_id},
            "driver": {"name": cfg.driver, **schema.to_dict(cfg.driver_settings)},
            **{t: schema.to_dict(getattr(cfg, t)) for t in ("zenoh", "daemon", "log")}}


def _absolute(t: Any, cls: type) -> Any:
    """A table given to write_machine_file with its relative paths made absolute (from the current directory)."""
    if not isinstance(t, Mapping):
        return t
    out = {k: list(v) if isinstance(v, tuple) else v for k, v in t.items()}
    for e in entries(cls):
        v = out.get(e.key)
        if e.kind and e.kind.name == "path" and isinstance(v, str) and v and "\0" not in v:
            out[e.key] = os.path.abspath(os.path.join(os.getcwd(), os.path.expanduser(v)))
    return out


def write_machine_file(path: str | os.PathLike[str], *, mission_path: str | os.PathLike[str], agent_id: str,
                       driver: str = "kinematic", listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer",
                       zenoh: Mapping[str, Any] | None = None, daemon: Mapping[str, Any] | None = None,
                       log: Mapping[str, Any] | None = None, driver_tables: Mapping[str, Mapping[str, Any]] | None = None) -> None:
    """Write a machine file that :func:`load_machine` reads back to these settings.

    ``daemon``, ``log``, ``zenoh`` (the ``[zenoh]`` keys other than mode, listen and
    connect) and ``driver_tables`` (driver name -> its ``[driver.<name>]`` keys) hold keys
    of the file with their values (tuples allowed, None left out). Relative paths given
    here (``mission_path``, ``log.file``, a driver's path keys) are taken from the current
    directory and written absolute, so the file works wherever it is put.

    Everything but the mission's contents is checked first (the mission file need not
    exist yet, so ``agent_id`` is only checked to be a valid id): a bad value raises
    :class:`MachineError` naming ``path`` and the key, and nothing is written. The file is
    replaced atomically; I/O problems raise :class:`OSError`.
    """
    src = os.fspath(path)
    if not isinstance(mission_path, (str, os.PathLike)):
        raise MachineError(src, "mission", f"expected the path of the mission file, {found(mission_path)}")
    for name, seq in (("listen", listen), ("connect", connect)):
        if isinstance(seq, str) or not isinstance(seq, Sequence):
            raise MachineError(src, f"zenoh.{name}", f"expected a list of endpoints, {found(seq)}")
    for name, t in (("zenoh", zenoh), ("daemon", daemon), ("log", log), ("driver", driver_tables)):
        if t is not None and not isinstance(t, Mapping):
            raise MachineError(src, name, f"expected a dict of [{name}] keys, {found(t)}")
    zen = dict(zenoh or {})
    for k in ("mode", "listen", "connect"):
        if k in zen:
            raise MachineError(src, f"zenoh.{k}", f"give {k} as the {k}= argument, not in zenoh=")
    mission_text = os.fspath(mission_path)
    data: dict[str, Any] = {"mission": os.path.abspath(os.path.expanduser(mission_text)) if isinstance(mission_text, str) and mission_text
                            else mission_text, "agent": {"id": agent_id},
                            "driver": {"name": driver}}
    for name, t in (driver_tables or {}).items():
        cls = _registry().settings_class(name) if isinstance(name, str) else None
        data["driver"][name] = _absolute(t, cls) if cls is not None else t
    data["zenoh"] = _absolute({"mode": mode, "listen": list(listen), "connect": list(connect), **zen}, ZenohSettings)
    for name, t, cls in (("daemon", daemon, DaemonSettings), ("log", log, LogSettings)):
        if t is not None:
            data[name] = _absolute(t, cls)
    try:
        text = _toml_text(data, f"Machine file of agent {agent_id if is_valid_name(agent_id) else '?'} (written by "
                                "agentd.config.machine.write_machine_file).")
    except _Unwritable as e:
        raise MachineError(src, e.key, e.message) from None
    f, _, _ = _parse(schema.tomllib.loads(text), src, os.path.dirname(os.path.abspath(src)))  # the writer's own output
    if f.agent.id is None:
        raise MachineError(src, "agent.id", f"expected an agent id, {found(agent_id)}")
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(src)), prefix=".machine-", suffix=".toml.tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as out:
            out.write(text)
        os.replace(tmp, src)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
