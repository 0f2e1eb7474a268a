"""What a moving formation needs at run time, the same for the daemon and the batch simulator.

:class:`ConstantVelocity` estimates a vehicle's velocity from its recent positions, for the
plan told in its stead when its own is not known (a vehicle flown by someone else, or an
agent whose mission says ``shares_plan = false``): the neighbours then predict it at that
velocity over their horizon (docs/controller/moving.md, "Leaders").
"""

from __future__ import annotations

from collections import deque

import numpy as np

__all__ = ["BLOCKED_AFTER_S", "LEFT_BEHIND_AFTER_S", "PROGRESS_SHARE", "BlockedWatch", "ConstantVelocity", "CV_WINDOW_S", "lag_limit_m"]

#: the positions of about this long (s) give the velocity: a least-squares slope, so that a
#: position fix's noise is averaged over several ticks and a turn is seen within a third of a second
CV_WINDOW_S = 0.3


class ConstantVelocity:
    """The velocity (m/s, world ENU) of a vehicle from its positions at ticks of period ``T``:
    the least-squares slope over the last :data:`CV_WINDOW_S` (at least 2 samples)."""

    def __init__(self, T: float, window_s: float = CV_WINDOW_S):
        self.T = float(T)
        self._n = max(2, int(round(window_s / self.T)) + 1)
        self._k: deque[float] = deque(maxlen=self._n)
        self._x: deque[np.ndarray] = deque(maxlen=self._n)

    def add(self, k: int, position_m) -> np.ndarray:
        """Take the position at tick k; returns the velocity estimate now (zeros until two
        ticks are known). A tick older than the last one starts the estimate again."""
        if self._k and k <= self._k[-1]:
            self._k.clear()
            self._x.clear()
        self._k.append(float(k))
        self._x.append(np.asarray(position_m, float).copy())
        return self.velocity()

    def velocity(self) -> np.ndarray:
        if len(self._k) < 2:
            return np.zeros(3)
        t = np.asarray(self._k) * self.T
        t = t - t.mean()
        X = np.asarray(self._x)
        return (t[:, None] * (X - X.mean(axis=0))).sum(axis=0) / float(t @ t)


#: the window (s) over which a path-tracking agent judges the progress of the formation
#: centre it sees: beyond the lag limit and with less than :data:`PROGRESS_SHARE` of the
#: reference's motion made good, the fleet is held up
BLOCKED_AFTER_S = 2.0
#: the same window for the agent's own slot: longer, since an agent parting around a post
#: falls behind for a while and catches up (its deadlock escape, 3 deadlock_s, included twice),
#: and a stuck one stays stuck
LEFT_BEHIND_AFTER_S = 8.0
#: the agent's own lag is judged beyond this many times the limit: parting around a post, an
#: agent strays from its slot by the post's size and D (1.2 m and more, measured) and comes back
LEFT_BEHIND_LIMITS = 2.0
#: the share of the reference's motion over the window that counts as progress
PROGRESS_SHARE = 0.25


def lag_limit_m(mission) -> float:
    """path.max_lag_m, or (0) twice avoidance.D: how far a path-tracking agent's formation
    may fall from the moving reference before the fleet holds."""
    return mission.path.max_lag_m if mission.path.max_lag_m > 0 else 2.0 * mission.mpc.avoidance.D


class BlockedWatch:
    """Says when a path-tracking agent cannot follow, from each tick's result: beyond
    ``limit_m`` from the moving reference and falling behind it, having made good less than
    :data:`PROGRESS_SHARE` of the reference's motion over the last window. Judged for the
    formation centre it sees (``path_lag_m``, over :data:`BLOCKED_AFTER_S`: a post or a
    neighbour holds the fleet up) and for the agent itself (``slot_lag_m``, over
    :data:`LEFT_BEHIND_AFTER_S`: it is left behind). A formation that squeezes past a post
    slows down and catches up, and goes on; one that is stuck holds rather than stretch
    after a reference that flies on (docs/controller/moving.md, "Blocked")."""

    def __init__(self, T: float, limit_m: float):
        self.T, self.limit_m = float(T), float(limit_m)
        n = int(round(LEFT_BEHIND_AFTER_S / self.T)) + 1
        self._hist: deque[tuple[int, float, float, float]] = deque(maxlen=n)  # (k, centre lag, own lag, reference travelled)
        self._travel = 0.0

    def reset(self) -> None:
        """Judge afresh from now: after a formation change the slots jump, and the lag that
        follows is the new formation's to make good, not a block."""
        self._hist.clear()

    def update(self, k: int, path_lag_m: float, slot_lag_m: float, ref_speed_m_s: float, who: str) -> str | None:
        """The reason to hold at tick k, or None. ``ref_speed_m_s``: the reference's speed at k."""
        if self._hist and k != self._hist[-1][0] + 1:
            self._hist.clear()  # a gap (a hold, a restart): judge afresh
        self._travel += ref_speed_m_s * self.T
        self._hist.append((k, path_lag_m, slot_lag_m, self._travel))
        for col, window, limit, what in ((1, BLOCKED_AFTER_S, self.limit_m, "the formation centre it sees"),
                                         (2, LEFT_BEHIND_AFTER_S, LEFT_BEHIND_LIMITS * self.limit_m, "its own slot")):
            n = int(round(window / self.T))
            if len(self._hist) <= n:
                continue
            old, now = self._hist[-1 - n], self._hist[-1]
            moved = now[3] - old[3]  # m the reference flew over the window
            fell = now[col] - old[col]  # m the lag grew by
            if now[col] > limit and moved > 0 and fell >= (1.0 - PROGRESS_SHARE) * moved:
                return (f"{who}: {now[col]:.2f} m from {what} on the moving reference, which flew {moved:.2f} m in "
                        f"the last {window:.0f} s while the lag grew {fell:.2f} m (limit {limit:.2f} m, from "
                        "path.max_lag_m): blocked, the fleet holds")
        return None
