"""The common part of the simulated-plant drivers (``kinematic``, ``dynamic``,
``rotorpy``): a plant flown inside the daemon on wall-clock time.

The plant is advanced to the present on every call with the last command held, using
the wall-clock time elapsed since the previous call: the trajectory is what a vehicle
following the commands would fly, however the ticks are spaced. No thread is needed for
the dynamics. A subclass says which plant (:meth:`PlantDriver._new_plant`) and may
replace the landing (:meth:`PlantDriver._land`).

With ``state_file`` set, the position is saved there (atomically, at about 10 Hz, on the
driver's own thread) and a new driver resumes from it: a daemon that crashes and is
restarted finds its vehicle where it left it, as a real one would be.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time

import numpy as np

from typing import Annotated, Any

from pydantic import AfterValidator

from agentd.config.machine_settings import endpoint_ok
from agentd.control.errors import InvalidSettings
from agentd.control.keys import Kind, Str, Vec3, key

from drivers.base import Driver, DriverError, VehicleState, finite_velocity

__all__ = ["GROUND_Z_M", "LAND_SPEED_M_S", "PlantDriver", "PlantSettings"]


def _link(v: str) -> str:
    if v and not endpoint_ok(v, ("udp",), low=1):
        raise ValueError('expected "" (the plant flies inside this daemon) or the endpoint of a vehicle process like '
                         f'"udp/127.0.0.1:5555"; got {v!r}')
    return v


class PlantSettings:
    """The keys every simulated plant's table has (each class declares them in its own order)."""

    @staticmethod
    def start_m() -> Any:
        return key(None, unit="m", doc="start position, world ENU; default: the mission's")

    @staticmethod
    def command_timeout_s() -> Any:
        return key(0.5, ge=0, unit="s", doc="a command older than this is replaced by zero velocity; 0 = never")

    @staticmethod
    def vehicle_link() -> Any:
        return key("", doc='"" = the plant flies inside this daemon; "udp/HOST:PORT" = a vehicle process there flies it')

    @staticmethod
    def connect_timeout_s() -> Any:
        return key(5.0, gt=0, unit="s", doc="with vehicle_link: the vehicle process must answer within this")

    def __post_init__(self) -> None:
        if self.vehicle_link and getattr(self, "state_file", ""):
            raise InvalidSettings("state_file", "must be empty when vehicle_link is set: the vehicle process keeps its own state "
                                                "(it flies on when the daemon dies)")


StartM = Vec3 | None
VehicleLink = Annotated[Str, AfterValidator(_link), Kind("endpoint", "a string")]

LAND_SPEED_M_S = 0.5  #: descent speed of land()
GROUND_Z_M = 0.0
LANDED_HEIGHT_M = 0.02  #: a landing plant this close to the ground has landed


class PlantDriver(Driver):
    """A simulated plant inside the daemon. Settings need ``start_m``,
    ``command_timeout_s`` and may have ``state_file``. ``log_name``: the logger of its
    messages (default ``agentd.driver.<name>``; a process flying many names each one)."""

    def __init__(self, settings: Any, start_m, *, clock=time.time, log_name: str = ""):
        self.settings = settings
        self._log = logging.getLogger(log_name or f"agentd.driver.{self.name}")
        self._clock = clock
        start = np.asarray(settings.start_m if settings.start_m is not None else start_m, float)
        self._plant = self._new_plant(start)
        self._yaw_rate = 0.0
        self._command = np.zeros(3)
        self._command_t: float | None = None  # wall time of the last send_velocity
        self.timeouts = 0  #: commands that expired (the plant braked)
        self._landing = False
        self._landed = False
        self._lock = threading.Lock()
        self._t = None  # wall time the plant is at
        self._stop = threading.Event()
        self._saver: threading.Thread | None = None
        self._closed = False

    @classmethod
    def from_config(cls, cfg: Any) -> Driver:
        """The plant inside the daemon, or, with ``vehicle_link`` set, a
        :class:`drivers.plant_link.PlantLink` to the vehicle process that flies it."""
        settings = cfg.driver_settings.get(cls.name) or cls.settings_class()
        if getattr(settings, "vehicle_link", ""):
            from drivers.plant_link import PlantLink

            return PlantLink(cls.name, settings.vehicle_link, connect_timeout_s=settings.connect_timeout_s)
        return super().from_config(cfg)

    @property
    def phase(self) -> str:
        """"flying", "landing" or "landed" (landed stays landed)."""
        with self._lock:
            return "landed" if self._landed else "landing" if self._landing else "flying"

    def _new_plant(self, start_m: np.ndarray):
        """The plant, at rest (hovering) at ``start_m``: ``position_m``, ``velocity_m_s``
        and ``step(command_m_s, dt_s, yaw_rate_rad_s)``; ``yaw_rad`` if it has a heading."""
        raise NotImplementedError

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> None:
        path = getattr(self.settings, "state_file", "")
        if path:
            resumed = self._resume(path)
            if resumed is not None:
                self._plant = self._new_plant(resumed)
                self._log.info("resumed at %s from %s", np.round(resumed, 3).tolist(), path)
            self._save(path)
            self._saver = threading.Thread(target=self._save_loop, args=(path,), name="kinematic-state", daemon=True)
            self._saver.start()
        self._t = self._clock()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._saver is not None:
            self._saver.join(timeout=2.0)
        if getattr(self.settings, "state_file", ""):
            self._save(self.settings.state_file)

    # ----------------------------------------------------------------- commands
    def state(self) -> VehicleState:
        with self._lock:
            now = self._advance()
            p = self._plant.position_m.copy()
            v = self._plant.velocity_m_s.copy()
            yaw = float(getattr(self._plant, "yaw_rad", 0.0))
            landed = self._landed
        return VehicleState(p, v, yaw, now, True, not landed, "landed" if landed else "")

    def send_velocity(self, velocity_world_m_s, yaw_rate_rad_s: float = 0.0) -> None:
        u, r = finite_velocity(self.name, velocity_world_m_s, yaw_rate_rad_s)
        with self._lock:
            self._advance()
            if self._landing or self._landed:
                return  # landed stays landed; start() again to fly
            self._command = u.copy()
            self._yaw_rate = r
            self._command_t = self._t

    def hold(self) -> None:
        with self._lock:
            self._advance()
            if not (self._landing or self._landed):
                self._command = np.zeros(3)
                self._yaw_rate = 0.0

    def land(self) -> None:
        with self._lock:
            self._advance()
            if not self._landed:
                self._landing = True
                self._command = np.array([0.0, 0.0, -LAND_SPEED_M_S])
                self._yaw_rate = 0.0

    # ----------------------------------------------------------------- internals
    def _advance(self) -> float:
        now = self._clock()
        if self._t is None:
            raise DriverError("kinematic: start() was not called")
        dt = now - self._t
        if dt > 0:
            if self._landing:
                if self._land(dt):
                    self._command = np.zeros(3)
                    self._landing, self._landed = False, True
            elif not self._landed:
                self._fly(dt, now)
            self._t = now
        return now

    def _land(self, dt: float) -> bool:
        """Descend for ``dt`` at LAND_SPEED_M_S; True once on the ground."""
        self._plant.step(self._command, dt, 0.0)
        return float(self._plant.position_m[2]) <= GROUND_Z_M + LANDED_HEIGHT_M

    def _fly(self, dt: float, now: float) -> None:
        """Advance by dt with the command held until it expires, then zero (the watchdog)."""
        timeout = self.settings.command_timeout_s
        if timeout > 0 and self._command_t is not None and self._command.any():  # (3,) array; .any() is cheaper per step
            expires = self._command_t + timeout
            if now > expires:
                held = max(0.0, expires - self._t)
                if held > 0:
                    self._plant.step(self._command, held, self._yaw_rate)
                self._plant.step(np.zeros(3), dt - held, 0.0)
                self._command = np.zeros(3)
                self._yaw_rate = 0.0
                self.timeouts += 1
                self._log.warning("no velocity command for %.2f s: braking", timeout)
                return
        self._plant.step(self._command, dt, self._yaw_rate)

    def _snapshot(self) -> dict:
        """What a restarted daemon needs to know of the vehicle: where it was, when, and
        the command it was flying (a vehicle flies on while no daemon commands it)."""
        with self._lock:
            return {"position_m": self._plant.position_m.tolist(), "t_s": self._t,
                    "command_m_s": self._command.tolist(), "command_t_s": self._command_t}

    def _save(self, path: str) -> None:
        tmp = f"{path}.tmp"
        try:
            with open(tmp, "w") as f:
                json.dump(self._snapshot(), f)
            os.replace(tmp, path)
        except OSError as e:
            self._log.warning("cannot save the plant state to %s: %s", path, e.strerror or e)

    def _save_loop(self, path: str) -> None:
        while not self._stop.wait(0.1):
            self._save(path)

    def _resume(self, path: str):
        try:
            with open(path) as f:
                data = json.load(f)
            p = data["position_m"]
            if isinstance(p, list) and len(p) == 3 and all(isinstance(c, (int, float)) and math.isfinite(c) for c in p):
                return self._blind_flight(np.array(p, float), data, path)
            self._log.warning("%s: position_m is not 3 finite numbers; starting at the start position", path)
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError) as e:
            self._log.warning("%s: unreadable plant state (%s); starting at the start position", path, e)
        return None

    def _blind_flight(self, p: np.ndarray, data: dict, path: str) -> np.ndarray:
        """Where the vehicle is now: while no daemon ran, it flew on its last command until
        its watchdog (``command_timeout_s``) braked it, as a real vehicle does on its own
        setpoint timeout. A state file without that (an older one) resumes where it says."""
        # wall times (s) of the saved state and of the last command; the command (m/s, world ENU)
        t_s, u_m_s, command_t_s = data.get("t_s"), data.get("command_m_s"), data.get("command_t_s")
        real = (int, float)
        if not (isinstance(t_s, real) and isinstance(command_t_s, real) and isinstance(u_m_s, list) and len(u_m_s) == 3
                and all(isinstance(c, real) and math.isfinite(c) for c in (t_s, command_t_s, *u_m_s))):
            return p
        timeout = self.settings.command_timeout_s
        now = self._clock()
        end_s = min(command_t_s + timeout, now) if timeout > 0 else now
        blind_s = max(0.0, end_s - t_s)
        if blind_s <= 0 or not np.any(u_m_s):
            return p
        q = p + np.asarray(u_m_s, float) * blind_s
        q[2] = max(q[2], GROUND_Z_M)
        self._log.warning("%s: the vehicle flew on, blind, for %.2f s on its last command %s while no daemon "
                          "commanded it (%.2f m)", path, blind_s, np.round(u_m_s, 3).tolist(),
                          float(np.linalg.norm(q - p)))
        return q
