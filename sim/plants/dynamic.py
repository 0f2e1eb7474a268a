"""The dynamic plant: the 12-state quadrotor (:mod:`sim.plants.quadrotor`) flown by its
low-level controller, behind the same small interface as the kinematic plant.

``step(command_m_s, dt_s, yaw_rate_rad_s)`` advances by ``dt_s`` with a world-ENU
velocity command held: at the internal rate (default 1 kHz) the feedback-linearising
controller (:mod:`sim.plants.fbl`) computes thrust and torques, the mixer turns them into rotor
speeds within their limits, and one RK4 step integrates the model with those speeds
held. A remainder shorter than one internal step is carried to the next call, so the
plant's clock is exact however the calls are spaced.

``step_attitude(...)`` flies it the way a Bebop's own autopilot is commanded (tilt
angles, vertical speed, yaw rate) for the Bebop emulator: a PD attitude loop and a
vertical-speed loop instead of the velocity controller.

Pure math: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from agentd.control.errors import InvalidSettings

from sim.plants.fbl import FblGains, VelocityController, wrap_pi
from sim.plants.base import FixedSteps
from sim.plants.quadrotor import VEHICLES, Mixer, QuadrotorParams, rk4_step

__all__ = ["AttitudeGains", "DynamicPlant", "vehicle_params"]

#: rates accepted for the internal step (Hz)
MIN_RATE_HZ, MAX_RATE_HZ = 50.0, 20000.0


def vehicle_params(name: str, **overrides) -> QuadrotorParams:
    """A parameter set of :data:`sim.plants.quadrotor.VEHICLES` by name (with fields replaced)."""
    if name not in VEHICLES:
        raise InvalidSettings("vehicle", f"unknown vehicle {name!r}; known: {', '.join(sorted(VEHICLES))}")
    p = VEHICLES[name]
    return replace(p, **overrides) if overrides else p


@dataclass(frozen=True)
class AttitudeGains:
    """The attitude-command mode (:meth:`DynamicPlant.step_attitude`): a PD on roll and
    pitch (natural frequency, damping ratio), a P loop on the vertical speed and on the yaw
    rate, as a small quadrotor's own autopilot does."""

    tilt_natural_rad_s: float = 15.0
    tilt_damping: float = 0.8
    vertical_speed_gain_1_s: float = 4.0
    yaw_rate_gain_1_s: float = 8.0


@dataclass
class DynamicPlant:
    """One simulated quadrotor with its low-level controller (see the module docstring)."""

    params: QuadrotorParams
    rate_hz: float = 1000.0
    gains: FblGains = field(default_factory=FblGains)
    ground_z_m: float | None = None  #: a floor (m); None = none (the batch simulator flies in free air)

    def __post_init__(self) -> None:
        if not (isinstance(self.rate_hz, (int, float)) and MIN_RATE_HZ <= self.rate_hz <= MAX_RATE_HZ):
            raise InvalidSettings("rate_hz", f"must be in [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz; got {self.rate_hz!r}")
        self._h = 1.0 / self.rate_hz
        self._mixer = Mixer(self.params)
        self._ctl = VelocityController(self.params, self.gains)
        self._s: tuple = (0.0,) * 12
        self._u = (self.params.mass_kg * self.params.gravity_m_s2, 0.0, 0.0, 0.0)  #: inputs of the last step
        self._clock = FixedSteps(self._h)
        self.steps = 0  #: internal steps integrated
        self.saturated_steps = 0  #: steps in which a rotor hit its speed limit
        self._ctl.reset(self._s)

    @classmethod
    def at(cls, position_m, vehicle: str | QuadrotorParams = "generic_1kg", *, yaw_rad: float = 0.0, **kw) -> "DynamicPlant":
        """Hovering at ``position_m`` (world ENU, m), heading ``yaw_rad``."""
        params = vehicle if isinstance(vehicle, QuadrotorParams) else vehicle_params(vehicle)
        plant = cls(params, **kw)
        p = [float(c) for c in np.asarray(position_m, float)]
        plant.state = (p[0], p[1], p[2], 0.0, 0.0, 0.0, 0.0, 0.0, float(yaw_rad), 0.0, 0.0, 0.0)
        return plant

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> tuple:
        """The 12 states (x, y, z, vx, vy, vz, phi, theta, psi, wx, wy, wz)."""
        return self._s

    @state.setter
    def state(self, s) -> None:
        s = tuple(float(x) for x in s)
        if len(s) != 12 or not all(math.isfinite(x) for x in s):
            raise ValueError(f"state must be 12 finite numbers; got {s!r}")
        self._s = s
        self._ctl.reset(s)

    @property
    def position_m(self) -> np.ndarray:
        return np.array(self._s[0:3])

    @position_m.setter
    def position_m(self, p) -> None:  # the emulators keep the vehicle above their floor
        p = [float(c) for c in np.asarray(p, float)]
        self._s = (p[0], p[1], p[2]) + self._s[3:]

    @property
    def velocity_m_s(self) -> np.ndarray:
        return np.array(self._s[3:6])

    @velocity_m_s.setter
    def velocity_m_s(self, v) -> None:
        v = [float(c) for c in np.asarray(v, float)]
        self._s = self._s[0:3] + (v[0], v[1], v[2]) + self._s[6:]

    @property
    def attitude_rad(self) -> tuple[float, float, float]:
        """(roll phi, pitch theta, yaw psi): Z-Y-X Euler angles, body x forward, y left, z up."""
        return self._s[6], self._s[7], self._s[8]

    @property
    def yaw_rad(self) -> float:
        return self._s[8]

    @property
    def body_rates_rad_s(self) -> tuple[float, float, float]:
        return self._s[9], self._s[10], self._s[11]

    @property
    def inputs(self) -> tuple[float, float, float, float]:
        """(thrust N, tau_x, tau_y, tau_z N m) applied in the last internal step."""
        return self._u

    @property
    def guard_updates(self) -> int:
        """Internal steps in which the controller's singularity guard engaged."""
        return self._ctl.guard_updates

    # ------------------------------------------------------------------ stepping
    def _n_steps(self, dt_s: float) -> int:
        return self._clock.take(dt_s)

    def step(self, command_m_s, dt_s: float, yaw_rate_rad_s: float = 0.0) -> None:
        """Advance by ``dt_s`` following the world-ENU velocity command (held)."""
        v_ref = [float(c) for c in np.asarray(command_m_s, float)]
        r = float(yaw_rate_rad_s)
        h, ctl = self._h, self._ctl
        s = self._s
        for _ in range(self._n_steps(dt_s)):
            s = self._integrate(s, ctl.update(s, v_ref, r, h))
        self._s = s

    def step_attitude(self, roll_rad: float, pitch_rad: float, yaw_rate_rad_s: float, vz_m_s: float, dt_s: float,
                      gains: AttitudeGains = AttitudeGains()) -> None:
        """Advance by ``dt_s`` holding a roll (+ = right side down), a pitch (+ = nose down,
        forward), a yaw rate (+ = counter-clockwise) and a vertical speed (+ = up)."""
        p = self.params
        ix, iy, iz = p.inertia_kg_m2
        kp, kd = gains.tilt_natural_rad_s**2, 2.0 * gains.tilt_damping * gains.tilt_natural_rad_s
        s = self._s
        for _ in range(self._n_steps(dt_s)):
            ph, th, wx, wy, wz, vz = s[6], s[7], s[9], s[10], s[11], s[5]
            c = max(0.3, math.cos(ph) * math.cos(th))
            thrust = p.mass_kg * (p.gravity_m_s2 + p.linear_drag_1_s * vz + gains.vertical_speed_gain_1_s * (vz_m_s - vz)) / c
            thrust = min(p.max_thrust_n, max(p.min_thrust_n, thrust))
            tx = ix * (kp * (roll_rad - ph) - kd * wx)
            ty = iy * (kp * (pitch_rad - th) - kd * wy)
            tz = iz * gains.yaw_rate_gain_1_s * (yaw_rate_rad_s - wz)
            s = self._integrate(s, (thrust, tx, ty, tz))
        self._s = s
        self._ctl.reset(s)  # a later velocity-mode step starts from here

    def _integrate(self, s: tuple, wanted: tuple[float, float, float, float]) -> tuple:
        """One internal step from ``s`` with the inputs (thrust N, torques N m) the rotors can
        give of ``wanted``, then the floor; counts the step and any rotor at its limit."""
        u, sat = self._mixer.saturate(*wanted)
        self.saturated_steps += sat
        self._u = u
        self.steps += 1
        return self._floor(rk4_step(s, u, self._h, self.params))

    def _floor(self, s: tuple) -> tuple:
        """The floor: the vehicle rests on it (no sinking, sliding or tumbling); heading kept."""
        g = self.ground_z_m
        if g is None or s[2] > g:
            return s
        if s[5] > 0.0:  # climbing away from it
            return s[:2] + (g,) + s[3:]
        return (s[0], s[1], g, 0.0, 0.0, 0.0, 0.0, 0.0, wrap_pi(s[8]), 0.0, 0.0, 0.0)

    @property
    def on_ground(self) -> bool:
        return self.ground_z_m is not None and self._s[2] <= self.ground_z_m + 1e-9 and self._s[5] <= 0.0
