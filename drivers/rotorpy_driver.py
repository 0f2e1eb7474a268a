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

from agentd.control.keys import Float, key, settings

from drivers.plant_driver import PlantDriver, PlantSettings, StartM, VehicleLink  # its GROUND_Z_M is 0, rotorpy's ground plane

try:
    from sim.plants.rotorpy_plant import RotorpyPlant
except ImportError as e:  # sim.plants.rotorpy_plant.RotorpyMissing names the extra: choosing this driver says so
    RotorpyPlant, _MISSING = None, str(e)
else:
    _MISSING = ""

__all__ = ["RotorpyDriver", "RotorpyDriverSettings"]


@settings("driver.rotorpy")
class RotorpyDriverSettings(PlantSettings):
    """Table ``[driver.rotorpy]``: the rotorpy simulator's quadrotor in its velocity
    abstraction (the optional extra ``[rotorpy]``), an independent physics model."""

    rate_hz: Float = key(200.0, ge=10, le=5000, unit="Hz", doc="rotorpy integration steps per simulated second")
    start_m: StartM = PlantSettings.start_m()
    command_timeout_s: Float = PlantSettings.command_timeout_s()
    vehicle_link: VehicleLink = PlantSettings.vehicle_link()
    connect_timeout_s: Float = PlantSettings.connect_timeout_s()

LAND_CHUNK_S = 0.05  #: landing is integrated in pieces this long (s), to stop at the touchdown


class RotorpyDriver(PlantDriver):
    name = "rotorpy"
    settings_class = RotorpyDriverSettings
    unavailable = _MISSING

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
