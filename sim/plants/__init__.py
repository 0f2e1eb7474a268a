"""The plants a simulated agent can fly, chosen by name, behind one small contract
(:mod:`sim.plants.base`).

``kinematic``: the thesis's point model (optionally with a first-order velocity lag);
``dynamic``: the 12-state quadrotor with its feedback-linearising controller (chapter
2.1-2.2); ``rotorpy``: the rotorpy simulator's multirotor in its velocity abstraction,
an independent physics model (the optional extra ``[rotorpy]``).

Pure models: nothing here touches the bus, a driver or the batch simulator.
"""

from __future__ import annotations

from sim.plants.base import DEFAULT_RATE_HZ, PLANTS, FixedSteps, Plant, PlantSpec

__all__ = ["DEFAULT_RATE_HZ", "PLANTS", "FixedSteps", "Plant", "PlantSpec", "make_plant"]


def make_plant(spec: PlantSpec, start_m) -> Plant:
    """A plant at rest (hovering) at ``start_m``."""
    if spec.kind == "kinematic":
        from sim.plants.kinematic import KinematicPlant

        return KinematicPlant.at(start_m, spec.tau_s)
    if spec.kind == "dynamic":
        from sim.plants.dynamic import DynamicPlant

        return DynamicPlant.at(start_m, spec.vehicle, rate_hz=spec.rate_hz)
    from sim.plants.rotorpy_plant import RotorpyPlant  # raises InvalidSettings naming the extra when missing

    return RotorpyPlant.at(start_m, rate_hz=spec.rate_hz)
