"""The contract every simulated plant keeps, and the spec that names one.

``kinematic``: the thesis's point model (optionally with a first-order velocity lag);
``dynamic``: the 12-state quadrotor with its feedback-linearising controller (chapter
2.1-2.2); ``rotorpy``: the rotorpy simulator's multirotor in its velocity abstraction,
an independent physics model (the optional extra ``[rotorpy]``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from agentd.control.errors import InvalidSettings

__all__ = ["DEFAULT_RATE_HZ", "PLANTS", "FixedSteps", "Plant", "PlantSpec"]

PLANTS = ("kinematic", "dynamic", "rotorpy")
#: the internal step rate (Hz) of the plants that have one, unless asked otherwise: the
#: dynamic plant's RK4 at 1 kHz; rotorpy's adaptive solver and low-level controller at 200 Hz
#: (0.9 ms of CPU per step: sim/plants/rotorpy_plant.py)
DEFAULT_RATE_HZ = {"dynamic": 1000.0, "rotorpy": 200.0}


class Plant(Protocol):
    """What an agent flies: world ENU, SI units."""

    position_m: np.ndarray  #: (3,)
    velocity_m_s: np.ndarray  #: (3,)

    def step(self, command_m_s: np.ndarray, dt_s: float, yaw_rate_rad_s: float = 0.0) -> None:
        """Advance by ``dt_s`` with the world-ENU velocity command (and yaw rate) held."""


class FixedSteps:
    """A fixed-step integrator's clock: how many whole steps of ``h_s`` a call of
    ``dt_s`` covers, the remainder carried to the next call (so the plant's time is exact
    however the calls are spaced)."""

    def __init__(self, h_s: float):
        self.h_s = h_s
        self._rest = 0.0  # time owed from earlier calls, < one step

    def take(self, dt_s: float) -> int:
        if not (dt_s >= 0 and math.isfinite(dt_s)):
            raise ValueError(f"dt_s must be a finite number >= 0; got {dt_s!r}")
        total = self._rest + dt_s
        n = int(total / self.h_s + 1e-9)
        self._rest = max(0.0, total - n * self.h_s)
        return n


@dataclass(frozen=True)
class PlantSpec:
    """Which plant, and its settings."""

    kind: str = "kinematic"  #: one of PLANTS
    tau_s: float = 0.0  #: kinematic: velocity time constant (s)
    vehicle: str = "generic_1kg"  #: dynamic: parameter set of sim.plants.quadrotor.VEHICLES
    rate_hz: float = 1000.0  #: dynamic: internal rate (Hz); rotorpy: its step rate

    def __post_init__(self) -> None:
        if self.kind not in PLANTS:
            raise InvalidSettings("plant", f"unknown plant {self.kind!r}; known: {', '.join(PLANTS)}")

    def substeps(self, T_s: float) -> int:
        """Into how many pieces the batch simulator cuts a tick of ``T_s`` so that the
        referee sees the motion between ticks: one for the lag-free kinematic point (it
        flies a straight segment, judged exactly), 5 ms pieces for a lagged one (its
        chord strays by a |dv/dt| h^2 / 8, under 0.1 mm at 5 m/s over tau = 0.15 s), and
        every internal step of the dynamic plants."""
        if self.kind == "kinematic":
            return 1 if self.tau_s <= 0 else max(1, math.ceil(T_s / 0.005 - 1e-9))
        return max(1, round(T_s * self.rate_hz))
