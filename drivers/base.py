"""The contract every output driver keeps, and the registry that picks one by name.

A driver is the daemon's only door to a vehicle (real or simulated). Its methods are
called from the control tick and must never block it: I/O runs on the driver's own
thread or task, :meth:`Driver.state` returns the latest cached state. Everything that
crosses this interface is world ENU, SI units; a driver converts to its vehicle's frames
(MAVLink local NED, Bebop body frame) inside itself.

Lifecycle: ``start()`` once (connect; arm and take off where the vehicle needs it), then
``state()`` / ``send_velocity()`` every tick, ``hold()`` / ``land()`` as the daemon's
policies decide, ``close()`` once (idempotent). A driver is a context manager.

Threads: the commands (``send_velocity``, ``hold``, ``land``) come from the daemon's tick
or from its plan watchdog (a grid time whose tick is late flies the published plan's
input, agentd/runtime/daemon.py), never two at once (the daemon serialises them), while
``state()`` may run on the tick meanwhile. So a driver guards what its commands and its
state share with a lock of its own, as every driver here does.

A driver is one module: a :class:`Driver` subclass with a ``name`` and a ``settings_class``
(the keys of its ``[driver.<name>]`` table). The registry finds them by itself (lazily, see
:func:`find`): the modules of this package, and the entry points of group
``agentd.drivers`` (``name = "module"`` or ``"module:Class"``) of other installed packages.
The machine loader (:mod:`agentd.config.machine`, a layer below) asks it by name.
"""

from __future__ import annotations

import abc
import importlib
import importlib.metadata
import importlib.util
import inspect
import pkgutil
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

__all__ = ["Driver", "DriverError", "StartCancelled", "VehicleState", "driver_class", "find", "finite_velocity",
           "known_drivers", "refresh", "settings_class"]


class DriverError(RuntimeError):
    """A driver could not start or was used wrongly; the text says what and why."""


class StartCancelled(DriverError):
    """start() gave up because :meth:`Driver.cancel_start` was called (SIGTERM or SIGINT
    during a take-off); the vehicle was left safe (landing, or disarmed on the ground)."""


@dataclass(frozen=True)
class VehicleState:
    """The latest state a driver knows of its vehicle."""

    position_m: np.ndarray  #: (3,) world ENU
    velocity_m_s: np.ndarray  #: (3,) world ENU
    yaw_rad: float  #: heading, counter-clockwise from east
    stamp_s: float  #: wall time of the measurement (time.time())
    healthy: bool  #: the link and the vehicle are fit to fly
    flying: bool  #: airborne (or, for a simulated plant, started)
    detail: str = ""  #: why it is unhealthy, or a short status


class Driver(abc.ABC):
    """One vehicle. Subclasses set ``name`` and implement every abstract method."""

    name: ClassVar[str] = ""
    #: the keys of its ``[driver.<name>]`` table: a class made with :func:`agentd.control.keys.settings`
    #: (a key typed :data:`agentd.config.schema.Path` is resolved against the machine file's directory)
    settings_class: ClassVar[type]
    unavailable: ClassVar[str] = ""  #: why it cannot fly here (a library missing); "" = it can

    @classmethod
    def from_config(cls, cfg: Any) -> "Driver":
        """Build the driver of this machine (an :class:`agentd.config.machine_settings.MachineConfig`)
        from its ``driver_settings[name]`` (defaults when the table is absent) and the
        agent's start in the mission (a simulated plant starts there; a vehicle climbs to its
        altitude). Drivers that need more override this."""
        settings = cfg.driver_settings.get(cls.name) or cls.settings_class()
        spec = cfg.mission.agents[cfg.mission.index(cfg.agent_id)]
        return cls(settings, spec.start_m)

    def attach(self, session: Any, fleet: str, agent_id: str) -> None:
        """Called by the daemon before :meth:`start` with its open Zenoh session, for a
        driver that reads the bus itself (a motion-capture pose on
        ``dmpc/<fleet>/mocap/<id>``). Callbacks must stay tiny. Default: nothing."""

    def cancel_start(self) -> None:
        """Called from a signal handler while :meth:`start` may be running, so it only sets
        a flag: a start() that arms and climbs should then stop soon, leave the vehicle
        safe (land it if it left the ground) and raise :class:`StartCancelled`. Default:
        nothing (start() runs to its end; the daemon then lands at once)."""

    @abc.abstractmethod
    def start(self) -> None:
        """Connect and make the vehicle ready to take velocity commands. Raises DriverError."""

    @abc.abstractmethod
    def state(self) -> VehicleState:
        """The latest state; never blocks."""

    @abc.abstractmethod
    def send_velocity(self, velocity_world_m_s: np.ndarray, yaw_rate_rad_s: float = 0.0) -> None:
        """Fly this world-ENU velocity (m/s) until the next command; never blocks."""

    @abc.abstractmethod
    def hold(self) -> None:
        """Stop and hover in place."""

    @abc.abstractmethod
    def land(self) -> None:
        """Land where it is (the vehicle stays landed until started again)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release every resource; safe to call twice."""

    def __enter__(self) -> "Driver":
        self.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def finite_velocity(who: str, velocity_world_m_s: Any, yaw_rate_rad_s: Any = 0.0) -> tuple[np.ndarray, float]:
    """A command checked at the driver's door: (3,) finite floats and a finite yaw rate,
    else DriverError naming the driver."""
    try:
        u = np.asarray(velocity_world_m_s, float)
        r = float(yaw_rate_rad_s)
    except (TypeError, ValueError):
        u, r = np.full(1, np.nan), float("nan")
    if u.shape != (3,) or not np.all(np.isfinite(u)):
        raise DriverError(f"{who}: velocity must be 3 finite numbers, got {velocity_world_m_s!r}")
    if not np.isfinite(r):
        raise DriverError(f"{who}: yaw rate must be a finite number, got {yaw_rate_rad_s!r}")
    return u.copy(), r


ENTRY_POINTS = "agentd.drivers"  #: the entry-point group of the drivers of other packages

_found: dict[str, type[Driver]] = {}  #: name -> driver class, as discovered
_scanned = False


def _drivers_in(obj: Any) -> list[type[Driver]]:
    """The drivers a module defines (or the one class an entry point names)."""
    if isinstance(obj, type):
        return [obj] if issubclass(obj, Driver) and obj.name else []
    return [c for c in vars(obj).values() if isinstance(c, type) and issubclass(c, Driver) and c.name
            and c.__module__ == obj.__name__ and not inspect.isabstract(c)]


def _add(obj: Any) -> None:
    for c in _drivers_in(obj):
        _found.setdefault(c.name, c)  # a name met first (this package's modules, then the entry points) wins


def _scan() -> None:
    """Every driver: this package's modules, then the entry points of group ``agentd.drivers``."""
    global _scanned
    import drivers

    for info in pkgutil.iter_modules(drivers.__path__, "drivers."):
        try:
            _add(importlib.import_module(info.name))
        except ImportError:  # a module whose own library is missing (a driver says so in ``unavailable``)
            continue
    for ep in importlib.metadata.entry_points(group=ENTRY_POINTS):
        try:
            _add(ep.load())
        except Exception:  # a broken third-party plugin does not stop the others
            continue
    _scanned = True


def find(name: str) -> type[Driver] | None:
    """The driver class called ``name``, or None. Lazy: the module named after the driver
    (``drivers.<name>``, ``drivers.<name>_driver``), then an entry point of that name, are
    tried before every module is imported, so that a drone flying one driver imports only it."""
    if not isinstance(name, str):
        return None
    for module in (f"drivers.{name}", f"drivers.{name}_driver") if name not in _found and name.isidentifier() else ():
        try:
            if importlib.util.find_spec(module) is not None:
                _add(importlib.import_module(module))
        except ImportError:
            pass
    if name not in _found:
        for ep in importlib.metadata.entry_points(group=ENTRY_POINTS, name=name):
            _add(ep.load())
    if name not in _found and not _scanned:
        _scan()
    return _found.get(name)


def known_drivers() -> list[str]:
    """The names of every driver, sorted (imports every driver module)."""
    if not _scanned:
        _scan()
    return sorted(_found)


def settings_class(name: str) -> type | None:
    """The settings class of the ``[driver.<name>]`` table, or None for no such driver."""
    cls = find(name)
    return None if cls is None else cls.settings_class


def refresh() -> None:
    """Forget what was discovered (after a package with drivers was installed or put on sys.path)."""
    global _scanned
    _found.clear()
    _scanned = False
    importlib.invalidate_caches()


def driver_class(name: str) -> type[Driver]:
    """The driver class registered under ``name``; DriverError listing the known names, or
    naming the library a driver needs."""
    cls = find(name)
    if cls is None:
        raise DriverError(f"unknown driver {name!r}; known drivers: {', '.join(known_drivers())}")
    if cls.unavailable:
        raise DriverError(f"driver {name!r} needs a library that is not installed: {cls.unavailable}")
    return cls
