"""The ``dynamic`` driver: the thesis's 12-state quadrotor with its feedback-linearising
velocity controller (:class:`sim.plants.dynamic.DynamicPlant`), flown inside the daemon.

Like ``kinematic`` (same watchdog, landing and ``state_file``,
:class:`drivers.plant_driver.PlantDriver`), but the vehicle has mass, inertia, rotor
limits and a heading: a velocity command is followed with a 0.42 s rise time (10-90 %), and the
yaw rate of the command is flown. The floor is at z = 0: a landing ends there.
"""

from __future__ import annotations

import numpy as np

from agentd.config.machine_settings import DynamicDriverSettings
from sim.plants.dynamic import DynamicPlant

from drivers.plant_driver import GROUND_Z_M, PlantDriver

__all__ = ["DynamicDriver"]


class DynamicDriver(PlantDriver):
    name = "dynamic"
    settings_class = DynamicDriverSettings

    def _new_plant(self, start_m: np.ndarray) -> DynamicPlant:
        return DynamicPlant.at(start_m, self.settings.vehicle, rate_hz=self.settings.rate_hz, ground_z_m=GROUND_Z_M)
