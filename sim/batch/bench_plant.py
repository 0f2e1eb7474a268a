"""`agentd bench-plant`: how fast the simulated plants run, without the controllers.

N plants (kinematic, dynamic or rotorpy) are stepped for ``seconds`` of simulated time
at the MPC's period T with a velocity command that changes every tick (a slow rotating
vector, so the dynamic plant's controller and rotor limits stay busy), exactly as the
batch simulator steps them. Reported: wall time per simulated second and the real-time
factor (simulated seconds per wall second) for all N together.
"""

from __future__ import annotations

import math
import os
import platform
import time

import numpy as np

from sim.plants import PlantSpec, make_plant

__all__ = ["run_plant_bench"]


def run_plant_bench(spec: PlantSpec, agents: int = 4, seconds: float = 10.0, period_s: float = 0.01,
                    *, progress=None) -> dict:
    plants = [make_plant(spec, (2.0 * k, 0.0, 1.0)) for k in range(agents)]
    ticks = int(round(seconds / period_s))
    t0 = time.perf_counter()
    for k in range(ticks):
        a = 0.5 * k * period_s
        cmd = np.array([1.5 * math.cos(a), 1.5 * math.sin(a), 0.2 * math.sin(3 * a)])
        for p in plants:
            p.step(cmd, period_s, 0.1)
        if progress is not None:
            progress(k + 1)
    wall = time.perf_counter() - t0
    steps = int(getattr(plants[0], "steps", 0)) or None
    return {
        "plant": spec.kind,
        **({"vehicle": spec.vehicle} if spec.kind == "dynamic" else {}),
        **({"rate_hz": spec.rate_hz} if spec.kind != "kinematic" else {}),
        "agents": agents,
        "simulated_s": round(ticks * period_s, 6),
        "period_s": period_s,
        "wall_s": round(wall, 4),
        "wall_ms_per_simulated_s": round(1e3 * wall / (ticks * period_s), 3),
        "real_time_factor": round(ticks * period_s / wall, 2),
        "internal_steps_per_plant": steps,
        "us_per_internal_step": round(1e6 * wall / (steps * agents), 3) if steps else None,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "processor": platform.processor() or platform.machine()},
    }
