"""`agentd bench-link DRIVER`: how fast a command given to a vehicle driver reaches the
vehicle, measured against the emulator in this process over real UDP on 127.0.0.1.

A loop like the daemon's calls ``send_velocity`` every T with a new value; the emulator
stamps the arrival of every setpoint it accepts. The latency of a command is the time
from the call to the first setpoint carrying its value; the setpoint gap is the largest
time between two accepted setpoints while the loop runs (PX4 drops out of OFFBOARD after
COM_OF_LOSS_T without one).
"""

from __future__ import annotations

import sys
import time

import numpy as np

__all__ = ["run_bench_link"]


def _driver(name: str, port: int):
    from drivers.mavlink import MavlinkDriverSettings
    from drivers.mavsdk_driver import MavsdkDriverSettings

    if name == "mavlink":
        from drivers.mavlink import MavlinkDriver

        return MavlinkDriver(MavlinkDriverSettings(url=f"udpin:127.0.0.1:{port}", connect_timeout_s=10.0), (0.0, 0.0, 1.0))
    from drivers.mavsdk_driver import MavsdkDriver

    return MavsdkDriver(MavsdkDriverSettings(url=f"udpin://127.0.0.1:{port}", connect_timeout_s=10.0), (0.0, 0.0, 1.0))


def run_bench_link(driver: str, *, commands: int = 600, period_s: float = 0.05, progress: bool = True) -> dict:
    """Fly ``commands`` ticks of period ``period_s`` (alternating small east velocities)
    and return latency median/p99/max, setpoint gaps, and the setpoint rate."""
    from sim.emulators.px4 import EmulatorSettings, PX4Emulator

    from agentd.tools.launch import free_udp_port

    port = free_udp_port()
    emu = PX4Emulator(EmulatorSettings(port=port))
    emu.start()
    drv = _driver(driver, port)
    try:
        drv.start()
        values = [0.1 + 0.001 * (k % 200) for k in range(commands)]  # each command distinct
        sent: list[tuple[float, float]] = []
        t_next = time.monotonic()
        t0_wall = time.time()
        for k, v in enumerate(values):
            t_next += period_s
            sent.append((time.time(), v))
            drv.send_velocity(np.array([v * (1 if k % 2 else -1), 0.0, 0.0]))
            if progress and k % 100 == 0:
                print(f"agentd bench-link: {k}/{commands}", file=sys.stderr)
            time.sleep(max(0.0, t_next - time.monotonic()))
        time.sleep(0.2)
        drv.hold()
        log = [e for e in list(emu.setpoint_log) if e[0] >= t0_wall]
        snap = emu.snapshot()
    finally:
        drv.close()
        emu.close()
    arrivals = np.array([e[0] for e in log])
    vy = np.array([e[2] for e in log])  # east = NED y
    lat = []
    lost = 0
    for k, (t_sent, v) in enumerate(sent):
        val = v * (1 if k % 2 else -1)
        idx = np.flatnonzero((arrivals >= t_sent) & (np.abs(vy - val) < 1e-6))
        if idx.size:
            lat.append(arrivals[idx[0]] - t_sent)
        else:
            lost += 1
    lat_ms = np.array(lat) * 1e3
    gaps = np.diff(arrivals) if arrivals.size > 1 else np.zeros(0)
    rate = (arrivals.size - 1) / (arrivals[-1] - arrivals[0]) if arrivals.size > 1 else 0.0
    return {
        "driver": driver,
        "commands": commands,
        "period_s": period_s,
        "setpoint_period_s": 1.0 / 20.0,
        "latency_ms": {
            "median": float(np.median(lat_ms)) if lat_ms.size else None,
            "p99": float(np.percentile(lat_ms, 99)) if lat_ms.size else None,
            "max": float(lat_ms.max()) if lat_ms.size else None,
        },
        "commands_not_seen": lost,
        "setpoints_received": int(arrivals.size),
        "setpoint_rate_hz": round(float(rate), 2),
        "max_setpoint_gap_ms": round(float(gaps.max()) * 1e3, 2) if gaps.size else None,
        "emulator_max_setpoint_gap_s": snap.get("max_setpoint_gap_s"),
    }
