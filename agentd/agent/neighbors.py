"""The neighbour policies of a daemon, in one place: what an agent does about a neighbour
whose data is old (stale) or whose daemon is gone (lost), how much room it keeps, and the
controller input (:class:`agentd.control.types.NeighborInfo`) a heard neighbour becomes.

The daemon (:mod:`agentd.runtime.daemon`) and the batch simulator (:mod:`sim.batch.trial`)
both turn what they heard into controller inputs with :func:`neighbour_input`, so what is
measured in simulation is what flies. Pure: settings and numbers in, a verdict out.

The policies (``[daemon]`` keys, :class:`agentd.config.machine_settings.DaemonSettings`):

- a neighbour is *lost* when its liveliness token vanished (its daemon died or left);
  it is *stale* when its newest state is more than ``stale_limit_ticks`` old;
- ``lost_policy`` / ``stale_policy`` = "obstacle": keep avoiding it at its last position,
  with the silent clearance (below), and stop using its plan; "hold": hover in place until
  every neighbour is fresh again; "land" (lost only): land where you are, for good.

A silent neighbour's vehicle may still be flying, blind, on its last setpoint, until its
own timeout (``blind_flight_s`` after its last message): a hovering agent cannot get out
of its way. So "hold" holds only once that flight can be over; until then the neighbour
is kept clear of as an obstacle (:func:`judge_neighbour`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agentd.control.types import NeighborInfo

__all__ = ["NeighbourVerdict", "aged_clearance_m", "aged_m_per_tick", "blind_flight_ticks", "judge_neighbour",
           "neighbor_clearance_m", "neighbour_input", "plan_known", "silent_clearance_m"]


@dataclass(frozen=True)
class NeighbourVerdict:
    """What to do about one neighbour this tick."""

    policy: str | None  #: None (fresh enough), "obstacle", "hold" or "land"
    reason: str  #: "" (fresh), "stale" or "lost"
    clearance_m: float  #: extra distance (m) on top of D to keep from it (when it is avoided)

    @property
    def avoid(self) -> bool:
        """It enters the QP (fresh, or taken for an obstacle)."""
        return self.policy in (None, "obstacle")

    @property
    def use_plan(self) -> bool:
        """Its published plan may be trusted for its prediction."""
        return self.policy is None


def judge_neighbour(lost: bool, age_ticks: int, daemon, m_per_tick: float, T_s: float) -> NeighbourVerdict:
    """The verdict on a neighbour whose newest data is ``age_ticks`` old and whose
    liveliness token is gone (``lost``). ``daemon``: the DaemonSettings; ``m_per_tick``:
    :func:`aged_m_per_tick` of the mission's controller; ``T_s``: the period."""
    stale = age_ticks > daemon.stale_limit_ticks
    reason = "lost" if lost else "stale" if stale else ""
    policy = daemon.lost_policy if lost else daemon.stale_policy if stale else None
    if policy == "hold" and age_ticks <= blind_flight_ticks(daemon, T_s):
        # its vehicle may still fly on, blind, on its last setpoint: keep clear of where it can
        # be (the silent clearance) until that flight is over, then hover
        policy = "obstacle"
    return NeighbourVerdict(policy, reason, neighbor_clearance_m(policy, age_ticks, m_per_tick, T_s, daemon))


def blind_flight_ticks(daemon, T_s: float) -> int:
    """Ticks after a neighbour's last message during which its vehicle may still be flying
    on its last setpoint: ``blind_flight_s``, and the tick that message is late anyway."""
    return int(math.ceil(daemon.blind_flight_s / T_s - 1e-9)) + 1


def plan_known(verdict: NeighbourVerdict, distributed: bool, age_ticks: int, plan_heard: bool) -> bool:
    """Whether a neighbour's plan in force at the tick before is known: its message of that
    tick came (``age_ticks`` <= 1) with its plan (``plan_heard``). Only a distributed fleet
    whose verdict trusts the plan asks; otherwise the plan is not used and nothing is
    unknown. An unknown plan is kept clear of as a whole box (NeighborInfo.known,
    docs/safety.md "Ticks that miss their deadline"); the daemon and the batch simulator
    both ask here."""
    return not (distributed and verdict.use_plan) or (age_ticks <= 1 and plan_heard)


def neighbour_input(
    neighbour_id: str,
    position_m: np.ndarray,
    offset_m: np.ndarray,
    plan_u_m_s: np.ndarray | None,
    age_ticks: int,
    *,
    lost: bool,
    daemon,
    m_per_tick: float,
    T_s: float,
    distributed: bool,
    consensus: bool,
    controlled: bool = True,
    plan_heard: bool = True,
    path_seq: int = 0,
) -> tuple[NeighbourVerdict, NeighborInfo | None]:
    """What one heard neighbour is to the controller this tick: the policy's verdict, and
    the controller input when the verdict keeps it in the QP (None when it asks to hold or
    land instead). ``position_m``, ``offset_m``, ``plan_u_m_s``: its newest message (the plan
    None when none came with it); ``age_ticks``: how old that message is; ``lost``: its
    liveliness token is gone; ``daemon``: the DaemonSettings; ``m_per_tick``:
    :func:`aged_m_per_tick`; ``consensus``: this agent listens to it; ``controlled``: it is
    not an anchor (an anchor's position is its plan); ``plan_heard``: its message of the
    tick before came with a plan (a daemon publishes one every tick it flies); ``path_seq``:
    the formation path it flies, as its state says (0: the mission's, which is what the
    batch simulator's agents all fly; -1: none; else a goto/path command's number)."""
    v = judge_neighbour(lost, age_ticks, daemon, m_per_tick, T_s)
    if not v.avoid:
        return v, None
    use_plan = distributed and v.use_plan
    return v, NeighborInfo(
        id=neighbour_id,
        position_m=position_m,
        offset_m=offset_m,
        plan_u_m_s=plan_u_m_s if (plan_u_m_s is not None and use_plan) else None,
        age_ticks=age_ticks,
        consensus=consensus,
        clearance_m=v.clearance_m,
        known=not controlled or plan_known(v, distributed, age_ticks, plan_heard),
        path_seq=int(path_seq),
    )


def aged_m_per_tick(controller) -> float:
    """How far (m) per tick a neighbour may stray from the plan it sent: T times the largest
    horizontal input component of ``controller`` (a ControllerSettings)."""
    c = controller
    return c.T * max(abs(x) for x in (*c.u_min[:2], *c.u_max[:2]))


def neighbor_clearance_m(policy: str | None, age_ticks: int, m_per_tick: float, T_s: float, daemon) -> float:
    """Extra distance (m) on top of D kept from one neighbour, by the policy applied to it:
    None (fresh enough) the aged clearance, "obstacle" (stale or lost, taken for an
    obstacle) the silent clearance; ``daemon`` is the DaemonSettings (the daemon and the
    batch simulator both call this)."""
    if policy == "obstacle":
        return silent_clearance_m(age_ticks, m_per_tick, daemon, T_s)
    return aged_clearance_m(age_ticks, m_per_tick)


def aged_clearance_m(age_ticks: int, m_per_tick: float) -> float:
    """Extra distance kept from a neighbour whose newest data is ``age_ticks`` old: past the
    one tick every message is, it may have left the plan it sent by up to one tick of the
    largest horizontal input component per tick. A margin, not a worst case: that would be
    |u_true - u_plan| up to 2 sqrt(2) |u|max per tick, which keeps a fleet with a cut link
    from re-forming (the figures behind both: docs/controller/measurements.md)."""
    return max(0, age_ticks - 1) * m_per_tick


def silent_clearance_m(age_ticks: int, m_per_tick: float, daemon, T_s: float) -> float:
    """Extra distance kept from a stale or lost neighbour taken for an obstacle at its last
    position (``stale_policy``/``lost_policy`` = "obstacle"): ``stale_clearance_m``, plus
    the aged clearance grown until its vehicle's blind flight is over. A daemon that died,
    or lost its link, leaves its vehicle on its last setpoint until the vehicle's own
    timeout (``blind_flight_s``) brakes it; until then it may be anywhere within
    |u|max times that of where it was last heard of (docs/controller/measurements.md)."""
    return daemon.stale_clearance_m + aged_clearance_m(min(age_ticks, blind_flight_ticks(daemon, T_s)), m_per_tick)
