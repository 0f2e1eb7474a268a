"""A driver wrapped in the mission's ``[[faults.driver_dropouts]]`` (fault injection).

While a dropout lasts, the link to the vehicle is as good as gone: :meth:`state` returns
the last state from before it, marked unhealthy ("driver dropout (fault injection)"),
and velocity and hold commands are not passed on, so the vehicle is left to its own
setpoint timeout (the simulated plants brake after ``command_timeout_s``). ``land`` is
still passed on: the injected fault must never stop a landing. The daemon's
``unhealthy_policy`` decides what happens meanwhile; afterwards everything flows again.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from typing import Any

from .base import Driver, VehicleState

__all__ = ["FaultyDriver"]

log = logging.getLogger("agentd.driver.faulty")


class FaultyDriver(Driver):
    def __init__(self, inner: Driver, out: Callable[[], bool]):
        """``out()``: True while the dropout lasts (the daemon's flight clock decides)."""
        self.inner = inner
        self.name = inner.name
        self._out = out
        self._last: VehicleState | None = None
        self._was_out = False
        self.dropped_commands = 0

    def _dropped(self) -> bool:
        out = bool(self._out())
        if out != self._was_out:
            log.warning("driver dropout (fault injection) %s", "begins" if out else "ends")
            self._was_out = out
        return out

    def attach(self, session: Any, fleet: str, agent_id: str) -> None:
        self.inner.attach(session, fleet, agent_id)

    def start(self) -> None:
        self.inner.start()

    def state(self) -> VehicleState:
        if self._dropped() and self._last is not None:
            return dataclasses.replace(self._last, healthy=False, detail="driver dropout (fault injection)")
        self._last = self.inner.state()
        return self._last

    def send_velocity(self, velocity_world_m_s, yaw_rate_rad_s: float = 0.0) -> None:
        if self._dropped():
            self.dropped_commands += 1
            return
        self.inner.send_velocity(velocity_world_m_s, yaw_rate_rad_s)

    def hold(self) -> None:
        if self._dropped():
            self.dropped_commands += 1
            return
        self.inner.hold()

    def land(self) -> None:
        self.inner.land()

    def close(self) -> None:
        self.inner.close()
