"""The kinematic plant: a point that follows its velocity command, optionally with lag.

With ``tau_s = 0`` it is the thesis's model (4.1), x(k+1) = x(k) + T u(k), exactly.
With ``tau_s > 0`` the velocity follows the command as a first-order system
dv/dt = (u - v) / tau, integrated exactly over each step (zero-order hold on u).
Pure math: state in, state out; no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class KinematicPlant:
    position_m: np.ndarray  #: (3,) world ENU
    velocity_m_s: np.ndarray  #: (3,) world ENU
    tau_s: float = 0.0  #: velocity time constant (s); 0 = ideal velocity tracking

    @classmethod
    def at(cls, position_m, tau_s: float = 0.0) -> "KinematicPlant":
        return cls(np.asarray(position_m, float).copy(), np.zeros(3), tau_s)

    def step(self, command_m_s: np.ndarray, dt_s: float, yaw_rate_rad_s: float = 0.0) -> None:
        """Advance by dt_s with the velocity command held constant (a point has no
        heading: the yaw rate is ignored)."""
        u = np.asarray(command_m_s, float)
        if self.tau_s <= 0:
            self.position_m = self.position_m + dt_s * u
            self.velocity_m_s = u.copy()
            return
        a = math.exp(-dt_s / self.tau_s)
        v0 = self.velocity_m_s
        # x(dt) = x0 + u dt + (v0 - u) tau (1 - e^{-dt/tau}); v(dt) = u + (v0 - u) e^{-dt/tau}
        self.position_m = self.position_m + u * dt_s + (v0 - u) * self.tau_s * (1.0 - a)
        self.velocity_m_s = u + (v0 - u) * a
