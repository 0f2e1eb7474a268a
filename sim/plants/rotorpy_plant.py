"""The ``rotorpy`` plant: rotorpy's multirotor (an independent physics model, not ours)
flown through its own velocity abstraction, behind the same small interface as the
kinematic and dynamic plants. Needs the optional extra ``[rotorpy]``.

The vehicle is rotorpy's standard parameter set, the AscTec Hummingbird
(``rotorpy.vehicles.hummingbird_params``: 0.5 kg, 0.17 m arms, rotor speeds 0-1500 rad/s,
5 ms motor lag, rotor drag, induced inflow, translational lift and parasitic drag on).
With ``control_abstraction='cmd_vel'`` rotorpy closes the loop itself: a P loop on the
world velocity (gain ``k_v`` = 10 1/s) gives the thrust vector, an SE(3) attitude PD
(``kp_att``, ``kd_att``) tilts the body to it, the allocation gives the rotor speeds,
and first-order motors follow them. That low-level controller runs once per step of
this plant, so ``rate_hz`` is both its control rate and its integration step; each step
is one ``scipy.integrate.solve_ivp`` call (adaptive RK45) with the rotor-speed command held.

Frames: rotorpy's world frame is ENU (x east, y north, z up: gravity is -z; its own
ArduPilot bridge converts it with an ENU->NED matrix) and its body frame is x forward,
y left, z up, so positions and velocities pass through unchanged and the heading is
counter-clockwise from east, as in the rest of the project.

Heading: rotorpy's velocity abstraction has no yaw input and drives the body x axis
towards world x, so a yaw-rate command is ignored and :attr:`RotorpyPlant.yaw_rad`
reports its heading (0 once settled).

Error limits (ours, on by default): rotorpy's velocity loop is unsaturated, so a large
velocity error asks for a tilt and a thrust the rotors cannot give; the rotor commands
that fall below zero are clipped, which unbalances the yaw torque. A 1 m/s step off the
x/y axes then yaws the vehicle by 0.8 rad, tilts it by 71 deg and climbs it by 0.34 m;
the land command from a 0.45 m/s cruise threw it 1.3 m sideways. So, as our own
controller does (:class:`sim.plants.fbl.FblGains`: 30 deg, 4 m/s^2), the velocity error fed to
rotorpy at each step is limited to what a 30 deg tilt and a 4 m/s^2 vertical acceleration
give with its gain (0.57 m/s across, 0.4 m/s up or down): rotorpy is asked for
``v + sat(command - v)``. With ``limit_errors=False`` it gets the command as it is.

Like :class:`sim.plants.dynamic.DynamicPlant`, ``step(command_m_s, dt_s)`` advances by exactly
``dt_s``: whole steps of ``1 / rate_hz`` are integrated and a remainder shorter than one
step is carried to the next call. No floor by default (the batch simulator flies in free
air); ``ground=True`` turns on rotorpy's ground plane at z = 0 (the daemon's driver).

Cost: about 0.9 ms of CPU per step (8 evaluations of rotorpy's derivative in its adaptive
solver), so 0.17 s per simulated second at 200 Hz. Each rotorpy step also draws 4 numbers
from numpy's legacy global generator (its motor noise, zero here): code seeding
``np.random`` globally would see its stream shift; the project's own code uses
``np.random.default_rng``.
"""

from __future__ import annotations

import math

import numpy as np

from agentd.control.errors import InvalidSettings

from sim.plants.base import FixedSteps

__all__ = ["MAX_RATE_HZ", "MAX_TILT_RAD", "MAX_VERTICAL_ACCEL_M_S2", "MIN_RATE_HZ", "RotorpyMissing", "RotorpyPlant",
           "VEHICLE", "hover_rotor_speeds"]

INSTALL_HINT = "pip install 'dmpc-agentd[rotorpy]' (from a checkout: pip install '.[rotorpy]')"


class RotorpyMissing(InvalidSettings, ImportError):
    """rotorpy cannot be imported: an :class:`InvalidSettings` for the ``plant`` (what the
    batch simulator's command line reports) that is also an ImportError (what the driver
    registry turns into a DriverError). Its text is the message alone, one line."""

    def __str__(self) -> str:
        return self.message


try:
    from rotorpy.vehicles.hummingbird_params import quad_params as _HUMMINGBIRD
    from rotorpy.vehicles.multirotor import Multirotor
except ImportError as _e:  # the extra is not installed (or rotorpy is broken)
    _name = getattr(_e, "name", None) or ""
    if _name == "rotorpy" or _name.startswith("rotorpy."):
        _why = "rotorpy is not installed; it is the optional extra [rotorpy]"
    else:
        _why = f"rotorpy cannot be imported ({_e}); reinstall the optional extra [rotorpy]"
    raise RotorpyMissing("plant", f"{_why}: {INSTALL_HINT}") from None

VEHICLE = "hummingbird"  #: the parameter set flown (rotorpy.vehicles.hummingbird_params)

#: step rates accepted (Hz): as the driver's settings allow
MIN_RATE_HZ, MAX_RATE_HZ = 10.0, 5000.0

#: the error limits (see the module docstring): the defaults of sim.plants.fbl.FblGains
MAX_TILT_RAD = math.radians(30.0)
MAX_VERTICAL_ACCEL_M_S2 = 4.0


def hover_rotor_speeds(params: dict, g: float = 9.81) -> np.ndarray:
    """The rotor speeds (rad/s) whose thrust k_eta w^2 carries the weight, all rotors alike."""
    n = int(params["num_rotors"])
    return np.full(n, math.sqrt(params["mass"] * g / (n * params["k_eta"])))


class RotorpyPlant:
    """One rotorpy multirotor in its velocity abstraction (see the module docstring)."""

    def __init__(self, position_m, rate_hz: float = 200.0, *, params: dict | None = None, ground: bool = False,
                 limit_errors: bool = True):
        if not (isinstance(rate_hz, (int, float)) and not isinstance(rate_hz, bool) and MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ):
            raise InvalidSettings("rate_hz", f"must be in [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz; got {rate_hz!r}")
        p = np.asarray(position_m, float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"position_m must be 3 finite numbers; got {position_m!r}")
        self.params = dict(_HUMMINGBIRD if params is None else params)  # rotorpy's module dict stays untouched
        self.rate_hz = float(rate_hz)
        self._h = 1.0 / self.rate_hz
        self._clock = FixedSteps(self._h)
        self.steps = 0  #: rotorpy steps integrated
        # rotorpy's default initial rotor speeds (1788.53 rad/s) do not hover this vehicle
        # (the hummingbird hovers at about 469 rad/s): start from an exact hover instead
        self._state = {
            "x": p.copy(),
            "v": np.zeros(3),
            "q": np.array([0.0, 0.0, 0.0, 1.0]),  # [i, j, k, w]: level, heading east
            "w": np.zeros(3),
            "wind": np.zeros(3),
            "rotor_speeds": hover_rotor_speeds(self.params),
        }
        self.vehicle = Multirotor(self.params, initial_state=self._state, control_abstraction="cmd_vel",
                                  enable_ground=bool(ground))
        # the hover speeds must use the gravity rotorpy integrates with
        self._state["rotor_speeds"] = hover_rotor_speeds(self.params, self.vehicle.g)
        k_v = float(self.vehicle.k_v)  # rotorpy's velocity gain (1/s)
        self.limit_errors = bool(limit_errors)
        self.max_error_xy_m_s = self.vehicle.g * math.tan(MAX_TILT_RAD) / k_v  #: limit of the horizontal error
        self.max_error_z_m_s = MAX_VERTICAL_ACCEL_M_S2 / k_v  #: limit of the vertical error

    @classmethod
    def at(cls, start_m, rate_hz: float = 200.0, *, ground: bool = False, limit_errors: bool = True) -> "RotorpyPlant":
        """Hovering at ``start_m`` (world ENU, m), heading east (yaw 0)."""
        return cls(start_m, rate_hz, ground=ground, limit_errors=limit_errors)

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> dict:
        """rotorpy's state dict (x, v, q [i, j, k, w], w body rates, wind, rotor_speeds); a copy."""
        return {k: np.array(v, float) for k, v in self._state.items()}

    @property
    def position_m(self) -> np.ndarray:
        return np.array(self._state["x"], float)

    @property
    def velocity_m_s(self) -> np.ndarray:
        return np.array(self._state["v"], float)

    @property
    def yaw_rad(self) -> float:
        """Heading, counter-clockwise from east (the Z of Z-Y-X Euler angles)."""
        x, y, z, w = (float(c) for c in self._state["q"])
        return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

    @property
    def tilt_rad(self) -> float:
        """Angle between the body z axis and the vertical."""
        x, y, _, _ = (float(c) for c in self._state["q"])
        return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y))))

    @property
    def rotor_speeds_rad_s(self) -> np.ndarray:
        return np.array(self._state["rotor_speeds"], float)

    @property
    def on_ground(self) -> bool:
        """On rotorpy's ground plane (only with ``ground=True``)."""
        return bool(self.vehicle._enable_ground) and float(self._state["x"][2]) <= 1e-3

    # ------------------------------------------------------------------ stepping
    def _n_steps(self, dt_s: float) -> int:
        return self._clock.take(dt_s)

    def step(self, command_m_s, dt_s: float, yaw_rate_rad_s: float = 0.0) -> None:
        """Advance by ``dt_s`` following the world-ENU velocity command (held), through
        the error limits unless they are off. The yaw rate is ignored: rotorpy's velocity
        abstraction holds the heading at east."""
        u = np.array(command_m_s, float).reshape(3)
        if not np.all(np.isfinite(u)):
            raise ValueError(f"command_m_s must be 3 finite numbers; got {command_m_s!r}")
        control = {"cmd_v": u}
        s, h, vehicle = self._state, self._h, self.vehicle
        lim_xy, lim_z = self.max_error_xy_m_s, self.max_error_z_m_s
        for _ in range(self._n_steps(dt_s)):
            if self.limit_errors:  # rotorpy is asked for v + sat(u - v)
                v = s["v"]
                ex, ey, ez = u[0] - v[0], u[1] - v[1], u[2] - v[2]
                n = math.hypot(ex, ey)
                if n > lim_xy:
                    ex, ey = ex * lim_xy / n, ey * lim_xy / n
                ez = min(lim_z, max(-lim_z, ez))
                control = {"cmd_v": np.array([v[0] + ex, v[1] + ey, v[2] + ez])}
            s = vehicle.step(s, control, h)
            self.steps += 1
        self._state = s
