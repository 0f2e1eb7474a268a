"""The ``kinematic`` driver: the simulated first-order plant, flown inside the daemon.

The plant is :class:`sim.plants.kinematic.KinematicPlant` (the thesis's x(k+1) = x(k) + T u(k)
with ``tau_s = 0``); the wall-clock stepping, the command watchdog, landing and the
``state_file`` that lets a restarted daemon find its vehicle where it left it are
:class:`drivers.plant_driver.PlantDriver`'s.
"""

from __future__ import annotations

import numpy as np

from agentd.config.schema import Path
from agentd.control.keys import Float, key, settings
from sim.plants.kinematic import KinematicPlant

from drivers.plant_driver import GROUND_Z_M, LAND_SPEED_M_S, PlantDriver, PlantSettings, StartM, VehicleLink

__all__ = ["KinematicDriver", "KinematicDriverSettings"]


@settings("driver.kinematic")
class KinematicDriverSettings(PlantSettings):
    """Table ``[driver.kinematic]``: the simulated first-order plant inside the daemon."""

    tau_s: Float = key(0.0, ge=0, unit="s", doc="velocity time constant; 0 = ideal velocity tracking (the thesis's model)")
    start_m: StartM = PlantSettings.start_m()
    state_file: Path = key("", doc="if set, the plant's position is saved here and resumed from it on restart")
    command_timeout_s: Float = PlantSettings.command_timeout_s()
    vehicle_link: VehicleLink = PlantSettings.vehicle_link()
    connect_timeout_s: Float = PlantSettings.connect_timeout_s()


class KinematicDriver(PlantDriver):
    name = "kinematic"
    settings_class = KinematicDriverSettings

    def _new_plant(self, start_m: np.ndarray) -> KinematicPlant:
        return KinematicPlant.at(start_m, self.settings.tau_s)

    def _land(self, dt: float) -> bool:
        """Straight down at LAND_SPEED_M_S, touching the ground at the exact instant."""
        z = self._plant.position_m[2]
        t_down = max(0.0, (z - GROUND_Z_M) / LAND_SPEED_M_S)
        if dt < t_down:
            self._plant.step(self._command, dt)
            return False
        self._plant.step(self._command, t_down)
        self._plant.position_m[2] = GROUND_Z_M
        self._plant.velocity_m_s = np.zeros(3)
        return True
