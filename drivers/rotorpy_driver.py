"""The ``rotorpy`` driver: rotorpy's multirotor (the AscTec Hummingbird parameter set, in
rotorpy's velocity abstraction; :class:`sim.plants.rotorpy_plant.RotorpyPlant`) flown inside
the daemon, an independent physics model to fly the fleet against. Needs the optional
extra ``[rotorpy]``: without it, choosing this driver is a DriverError naming the extra.

Like ``kinematic`` and ``dynamic`` (same watchdog, landing and ``state_file``,
:class:`drivers.plant_driver.PlantDriver`). rotorpy integrates ``rate_hz`` steps per
simulated second (its own low-level controller runs at that rate too). Its velocity
abstraction has no yaw input: the yaw rate of a command is ignored and the heading stays
at east (yaw 0). The floor is rotorpy's ground plane at z = 0: a landing ends on it (however
long the daemon leaves between two calls) instead of sinking through it. rotorpy's P-only
velocity loop against its rotor drag descends at about 0.46 m/s for the 0.5 m/s asked.
"""

from __future__ import annotations

import numpy as np

from agentd.config.machine_settings import RotorpyDriverSettings
from sim.plants.rotorpy_plant import RotorpyPlant  # RotorpyMissing (an ImportError) when the extra is not installed

from drivers.plant_driver import PlantDriver  # its GROUND_Z_M is 0, where rotorpy's ground plane is

__all__ = ["RotorpyDriver"]

LAND_CHUNK_S = 0.05  #: landing is integrated in pieces this long (s), to stop at the touchdown


class RotorpyDriver(PlantDriver):
    name = "rotorpy"
    settings_class = RotorpyDriverSettings

    def _new_plant(self, start_m: np.ndarray) -> RotorpyPlant:
        return RotorpyPlant.at(start_m, rate_hz=self.settings.rate_hz, ground=True)

    def _land(self, dt: float) -> bool:
        """Descend for ``dt``; True once rotorpy's ground plane holds the vehicle (z = 0,
        no vertical speed), not already at LANDED_HEIGHT_M above it with the descent
        speed still reported as the vehicle's. Flown in pieces of LAND_CHUNK_S that stop at
        the touchdown: resting on the ground costs rotorpy's solver 2.5 times as much per
        step as flying, and nothing moves any more."""
        plant, left = self._plant, dt
        while left > 0.0:
            piece = min(left, LAND_CHUNK_S)
            plant.step(self._command, piece, 0.0)
            left -= piece
            if plant.on_ground:
                return True
        return False
