"""Inputs and results of one controller tick."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class NeighborInfo:
    """What agent i knows of another agent j at this tick.

    ``position_m`` (3,) is j's world-ENU position as j reported it ``age_ticks`` ticks ago
    (1 when messages arrive one tick late). ``plan_u_m_s`` (L, 3) is the input sequence j
    planned at that same tick, row 0 being the input it applied then; ``None`` when j sends
    no plan (decentralized architecture, or an anchor). ``consensus`` marks graph
    neighbours (j in N_i): they enter i's consensus reference and connectivity terms; all
    neighbours given are avoided unless the avoidance settings say graph neighbours only.
    """

    id: str
    position_m: np.ndarray
    offset_m: np.ndarray
    plan_u_m_s: np.ndarray | None = None
    age_ticks: int = 1
    consensus: bool = True
    clearance_m: float = 0.0  #: added to D for this neighbour (m, >= 0): a stale or lost neighbour is kept clear of by more
    #: its plan in force at the tick before is known (its message of that tick arrived, plan
    #: and all). False: it may fly a plan this agent has not heard of, and the planes keep
    #: clear of everything it can fly since its last plan heard (docs/safety.md)
    known: bool = True
    #: the moving formation reference it flies (0: the mission's; each path command numbers
    #: its own): the planes share a pair's room by the reference's motion only when both fly the same
    path_seq: int = 0


class SolveStatus(enum.Enum):
    SOLVED = "solved"
    SOLVED_INACCURATE = "solved_inaccurate"
    FALLBACK = "fallback"  #: the solve failed or gave non-finite values: brake to zero
    UNCONTROLLED = "uncontrolled"  #: an anchor: it never moves
    #: no plan drawn: a neighbour's plan in force is not known and the plan in force does not
    #: keep clear of all it may fly; the plan in force flies on (told again)
    KEPT = "kept"


@dataclass(frozen=True)
class ControlResult:
    """Everything one tick of the controller produced.

    command_m_s (3,) is u(k|k), the velocity to send now (world ENU, m/s). plan_u_m_s
    (Hu, 3) and predicted_m (Hp, 3) are the optimal sequence and the positions it
    predicts; on a fallback they are the brake plan (zeros) and the current position held.
    """

    command_m_s: np.ndarray
    plan_u_m_s: np.ndarray
    predicted_m: np.ndarray
    status: SolveStatus
    solver_status: str  #: OSQP's own status text, or why the solve was not used
    iterations: int
    solve_time_s: float  #: OSQP's own run time
    tick_time_s: float  #: the whole tick: assemble + solve + checks
    slack_max: float  #: largest slack used on a safety row (0 when all hard rows held)
    beta: float  #: the tracking weight used this tick
    consensus_error_m: float  #: ||z_i - q_i(k)|| (or ||z_i - r_i(k)|| on a predefined path)
    neighbors_used: int  #: neighbours that entered the problem
    neighbors_dropped: int = 0  #: neighbours left out because all avoidance slots were taken
    #: planes: how far (m) a separating row's half-width was lowered to what the shifted plan keeps (0 when all held in full)
    relaxed_m: float = 0.0
    #: a moving formation reference: how far (m) the formation centre this agent sees (its own
    #: and its graph neighbours' formation points, averaged) is from it now
    path_lag_m: float = 0.0
    #: a moving formation reference: how far (m) this agent is from its own moving slot now
    slot_lag_m: float = 0.0
    #: (Hu, 3) m/s: the commands the vehicle flies from this tick on, when they differ from
    #: ``plan_u_m_s`` (what the neighbours are told): with a model that lags, the plan told is
    #: the predicted path's velocities and the commands lead them. None: the same
    commands_m_s: np.ndarray | None = None

    @property
    def flown_m_s(self) -> np.ndarray:
        """(L, 3) m/s: what the vehicle is commanded from this tick on, one row per grid time."""
        return self.plan_u_m_s if self.commands_m_s is None else self.commands_m_s

    @property
    def fallback(self) -> bool:
        return self.status is SolveStatus.FALLBACK

    @property
    def slack_active(self) -> bool:
        return self.slack_max > 1e-3
