"""The ``dynamic`` driver: the thesis's 12-state quadrotor with its feedback-linearising
velocity controller (:class:`sim.plants.dynamic.DynamicPlant`), flown inside the daemon.

Like ``kinematic`` (same watchdog, landing and ``state_file``,
:class:`drivers.plant_driver.PlantDriver`), but the vehicle has mass, inertia, rotor
limits and a heading: a velocity command is followed with a 0.42 s rise time (10-90 %), and the
yaw rate of the command is flown. The floor is at z = 0: a landing ends there.
"""

from __future__ import annotations

import numpy as np

from typing import Literal

from agentd.config.schema import Path
from agentd.control.keys import Float, key, settings
from sim.plants.dynamic import DynamicPlant

from drivers.plant_driver import GROUND_Z_M, PlantDriver, PlantSettings, StartM, VehicleLink

__all__ = ["DynamicDriver", "DynamicDriverSettings"]


@settings("driver.dynamic")
class DynamicDriverSettings(PlantSettings):
    """Table ``[driver.dynamic]``: the 12-state quadrotor of the thesis (chapter 2.1) with its
    feedback-linearising velocity controller (chapter 2.2), inside the daemon."""

    vehicle: Literal["generic_1kg", "bebop2"] = key("generic_1kg", doc="parameter set (sim/plants/quadrotor.py)")
    rate_hz: Float = key(1000.0, ge=50, le=20000, unit="Hz", doc="internal rate of the controller and the RK4 integrator")
    start_m: StartM = PlantSettings.start_m()
    state_file: Path = key("", doc="if set, the position is saved here and resumed from it on restart")
    command_timeout_s: Float = PlantSettings.command_timeout_s()
    vehicle_link: VehicleLink = PlantSettings.vehicle_link()
    connect_timeout_s: Float = PlantSettings.connect_timeout_s()


class DynamicDriver(PlantDriver):
    name = "dynamic"
    settings_class = DynamicDriverSettings

    def _new_plant(self, start_m: np.ndarray) -> DynamicPlant:
        return DynamicPlant.at(start_m, self.settings.vehicle, rate_hz=self.settings.rate_hz, ground_z_m=GROUND_Z_M)
