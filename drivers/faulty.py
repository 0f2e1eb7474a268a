"""A driver wrapped in the mission's ``[[faults.driver_dropouts]]`` (fault injection).

While a dropout lasts, the link to the vehicle is as good as gone: :meth:`state` returns
the last state from before it, marked unhealthy ("driver dropout (fault injection)"),
and velocity and hold commands are not passed on, so the vehicle is left to its own
setpoint timeout (the simulated plants brake after ``command_timeout_s``). ``land`` is
still passed on: the injected fault must never stop a landing. The daemon's
``unhealthy_policy`` decides what happens meanwhile; afterwards everything flows again.
Since the stale state is no newer than the last one published, the daemon withholds its
state and plan for the dropout (see ``daemon.state_max_age_s``).

A simulated plant keeps flying meanwhile, and nobody on the bus can see it: the daemon
does not know where it is. So that a referee (``agentd launch``'s watcher, a recording)
can judge the blind flight, the wrapper of a simulated plant publishes the plant's true
pose during a dropout on ``dmpc/<fleet>/mocap/<id>``, as a motion-capture system in the
room would. The daemons do not use it. (A real vehicle's driver is not given this: its
pose may already be a motion-capture one, e.g. the Bebop's.) A plant in a vehicle process
of its own (:class:`drivers.plant_link.PlantLink`) is given it too, from the state the
vehicle keeps sending; that vehicle also publishes its ground truth on
``dmpc/<fleet>/truth/<id>`` itself.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from collections.abc import Callable
from typing import Any

from agentd.bus import wire

from drivers.base import Driver, VehicleState
from drivers.plant_driver import PlantDriver
from drivers.plant_link import PlantLink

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
        self._lock = threading.Lock()  # state() (the tick) and commands (the tick or the daemon's plan watchdog) race here
        self.dropped_commands = 0
        self._truth_pub = None  # the referee's mocap publisher (simulated plants only)
        self._agent_id = ""
        self._truth_seq = 0

    def _dropped(self) -> bool:
        out = bool(self._out())
        with self._lock:
            if out != self._was_out:
                log.warning("driver dropout (fault injection) %s", "begins" if out else "ends")
                self._was_out = out
        return out

    def attach(self, session: Any, fleet: str, agent_id: str) -> None:
        self.inner.attach(session, fleet, agent_id)
        if isinstance(self.inner, (PlantDriver, PlantLink)) and session is not None:
            self._truth_pub = session.declare_publisher(wire.mocap_key(fleet, agent_id))
            self._agent_id = agent_id

    def _publish_truth(self, vs: VehicleState) -> None:
        msg = wire.MocapMsg(sender=self._agent_id, seq=self._truth_seq, stamp_s=vs.stamp_s,
                            position_m=vs.position_m, yaw_rad=vs.yaw_rad)
        self._truth_seq += 1
        try:
            self._truth_pub.put(wire.encode(msg))
        except Exception as e:  # the referee's view must never take the daemon down
            log.debug("true pose not published: %s", e)

    def start(self) -> None:
        self.inner.start()

    def cancel_start(self) -> None:
        self.inner.cancel_start()

    def state(self) -> VehicleState:
        if self._dropped() and self._last is not None:
            if self._truth_pub is not None:
                self._publish_truth(self.inner.state())
            return dataclasses.replace(self._last, healthy=False, detail="driver dropout (fault injection)")
        self._last = self.inner.state()
        return self._last

    def send_velocity(self, velocity_world_m_s, yaw_rate_rad_s: float = 0.0) -> None:
        if self._dropped():
            with self._lock:
                self.dropped_commands += 1
            return
        self.inner.send_velocity(velocity_world_m_s, yaw_rate_rad_s)

    def hold(self) -> None:
        if self._dropped():
            with self._lock:
                self.dropped_commands += 1
            return
        self.inner.hold()

    def land(self) -> None:
        self.inner.land()

    def close(self) -> None:
        if self._truth_pub is not None:
            try:
                self._truth_pub.undeclare()
            except Exception as e:  # the session may already be closed: nothing left to undeclare
                log.debug("truth publisher not undeclared on close: %s", e)
        self.inner.close()
