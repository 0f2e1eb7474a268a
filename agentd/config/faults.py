"""Fault injection: what a mission's ``[faults]`` table asks the daemons (and the batch
simulator) to do to themselves, so that loss, delay, partitions, clock offsets, driver
dropouts and crashes can be flown on purpose and measured.

Times are seconds of flight: from the moment the fleet is started (the daemon's first
flying tick; step 0 in the batch simulator). The network faults act on the receiving
side, per message of the neighbours' ``state`` streams (each state carries its plan): each receiver drops
a message with probability ``drop_rate`` (its own seeded generator, so runs repeat), holds
it back ``delay_s`` plus a uniform jitter in [-``jitter_s``, ``jitter_s``], and drops
every message of a partitioned link. Liveliness and fleet commands are left alone (a
partition here is of the data, as a lossy radio link would be before its lease expires).

This module is pure (no clock, no I/O); :mod:`agentd.bus.fleet`, :mod:`agentd.runtime.daemon` and
:mod:`sim.batch.trial` apply it.
"""

from __future__ import annotations

import zlib

import numpy as np

from agentd.config.schema import Name
from agentd.control.errors import InvalidSettings
from agentd.control.keys import Float, Int, key, settings

__all__ = ["ClockOffset", "FaultSettings", "LinkFaults", "Outage", "Partition"]


@settings("faults.partitions")
class Partition:
    """``[[faults.partitions]]``: the link between agents ``a`` and ``b`` carries nothing,
    either way, from ``start_s`` for ``duration_s``."""

    a: Name = key(doc="one agent of the link")
    b: Name = key(doc="the other agent")
    start_s: Float = key(0.0, ge=0, unit="s", doc="flight time the cut begins at")
    duration_s: Float = key(5.0, ge=0, unit="s", doc="how long it lasts")

    def __post_init__(self) -> None:
        if self.a == self.b:
            raise InvalidSettings("b", f"a link needs two agents; got {self.a!r} twice")

    def cuts(self, x: str, y: str, t_s: float) -> bool:
        return {x, y} == {self.a, self.b} and self.start_s <= t_s < self.start_s + self.duration_s


@settings("faults.clock_offsets")
class ClockOffset:
    """``[[faults.clock_offsets]]``: this agent's clock runs ``offset_s`` ahead (negative:
    behind) of the others; its tick grid and stamps move with it."""

    agent: Name = key(doc="the agent")
    offset_s: Float = key(0.0, ge=-10, le=10, unit="s", doc="how far its clock is ahead")


@settings("faults.driver_dropouts")
class Outage:
    """``[[faults.driver_dropouts]]`` / ``[[faults.crashes]]``: an agent's driver (or, in the
    batch simulator, its whole daemon) is gone from ``start_s`` for ``duration_s``."""

    agent: Name = key(doc="the agent")
    start_s: Float = key(0.0, ge=0, unit="s", doc="flight time it goes at")
    duration_s: Float = key(1.0, ge=0, unit="s", doc="how long it stays away")

    def covers(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.start_s + self.duration_s


@settings("faults")
class FaultSettings:
    """Table ``[faults]`` of a mission; all off by default."""

    drop_rate: Float = key(0.0, ge=0, le=1, doc="probability that a received state message (with its plan) is dropped")
    delay_s: Float = key(0.0, ge=0, le=60, unit="s", doc="added delay of every received state and plan message")
    jitter_s: Float = key(0.0, ge=0, le=60, unit="s", doc="the delay varies uniformly by +- this; never below 0")
    start_s: Float = key(0.0, ge=0, unit="s", doc="loss and delay begin at this flight time")
    duration_s: Float = key(0.0, ge=0, unit="s", doc="and last this long; 0 = until the end of the flight")
    seed: Int = key(0, ge=0, doc="seed of the drop and jitter draws (each receiver adds its index)")
    partitions: tuple[Partition, ...] = ()
    clock_offsets: tuple[ClockOffset, ...] = ()
    driver_dropouts: tuple[Outage, ...] = ()
    crashes: tuple[Outage, ...] = key((), doc="batch simulator only (a daemon is SIGKILLed from outside)")

    def __post_init__(self) -> None:
        if self.jitter_s > self.delay_s:
            raise InvalidSettings("jitter_s", f"must be <= delay_s ({self.delay_s:g}): a message cannot arrive before it is sent; got {self.jitter_s!r}")
        seen = set()
        for i, c in enumerate(self.clock_offsets):
            if c.agent in seen:
                raise InvalidSettings(f"clock_offsets[{i}].agent", f"{c.agent!r} has two clock offsets")
            seen.add(c.agent)

    # ------------------------------------------------------------------ queries
    @property
    def network(self) -> bool:
        """Any loss, delay or partition at all."""
        return self.drop_rate > 0 or self.delay_s > 0 or bool(self.partitions)

    @property
    def any(self) -> bool:
        return self.network or any(c.offset_s for c in self.clock_offsets) or bool(self.driver_dropouts) or bool(self.crashes)

    def agents_named(self) -> list[tuple[str, str]]:
        """(key, agent id) of every agent the table names, for the mission's id check."""
        out = []
        for i, p in enumerate(self.partitions):
            out += [(f"faults.partitions[{i}].a", p.a), (f"faults.partitions[{i}].b", p.b)]
        out += [(f"faults.clock_offsets[{i}].agent", c.agent) for i, c in enumerate(self.clock_offsets)]
        out += [(f"faults.driver_dropouts[{i}].agent", o.agent) for i, o in enumerate(self.driver_dropouts)]
        out += [(f"faults.crashes[{i}].agent", o.agent) for i, o in enumerate(self.crashes)]
        return out

    def network_on(self, t_s: float) -> bool:
        return t_s >= self.start_s and (self.duration_s == 0 or t_s < self.start_s + self.duration_s)

    def partitioned(self, a: str, b: str, t_s: float) -> bool:
        return any(p.cuts(a, b, t_s) for p in self.partitions)

    def clock_offset_s(self, agent: str) -> float:
        return next((c.offset_s for c in self.clock_offsets if c.agent == agent), 0.0)

    def driver_out(self, agent: str, t_s: float) -> bool:
        return any(o.agent == agent and o.covers(t_s) for o in self.driver_dropouts)

    def crashed(self, agent: str, t_s: float) -> bool:
        return any(o.agent == agent and o.covers(t_s) for o in self.crashes)

    def last_end_s(self) -> float:
        """When the last timed fault ends (s of flight); 0 if none is timed. Loss and delay
        without a duration never end: they count from 0 (the formation must be reached
        under them)."""
        ends = [p.start_s + p.duration_s for p in self.partitions]
        ends += [o.start_s + o.duration_s for o in self.driver_dropouts + self.crashes]
        if self.network and (self.drop_rate > 0 or self.delay_s > 0) and self.duration_s > 0:
            ends.append(self.start_s + self.duration_s)
        return max(ends, default=0.0)


class LinkFaults:
    """The network faults as one receiver sees them. ``admit(sender, t)`` says what happens
    to one message: ``("drop", reason)`` or ``("deliver", delay_s)``."""

    def __init__(self, faults: FaultSettings, receiver: str, receiver_index: int = 0):
        self.faults = faults
        self.receiver = receiver
        # one stream per receiver, the same in every run (str hash is salted per process)
        self._rng = np.random.default_rng([faults.seed, receiver_index, zlib.crc32(receiver.encode())])
        self.dropped = {"fault_loss": 0, "fault_partition": 0}
        self.delayed = 0

    def admit(self, sender: str, t_s: float) -> tuple[str, object]:
        f = self.faults
        if f.partitioned(sender, self.receiver, t_s):
            self.dropped["fault_partition"] += 1
            return "drop", "fault_partition"
        if not f.network_on(t_s):
            return "deliver", 0.0
        if f.drop_rate > 0 and self._rng.random() < f.drop_rate:
            self.dropped["fault_loss"] += 1
            return "drop", "fault_loss"
        d = f.delay_s
        if f.jitter_s > 0:
            d += self._rng.uniform(-f.jitter_s, f.jitter_s)
        if d > 0:
            self.delayed += 1
        return "deliver", max(0.0, d)
