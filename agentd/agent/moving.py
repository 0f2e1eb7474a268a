"""What a moving formation needs at run time, the same for the daemon and the batch simulator.

:class:`ConstantVelocity` estimates a vehicle's velocity from its recent positions, for the
plan told in its stead when its own is not known (a vehicle flown by someone else, or an
agent whose mission says ``shares_plan = false``): the neighbours then predict it at that
velocity over their horizon (docs/controller/moving.md, "Leaders").
"""

from __future__ import annotations

from collections import deque

import numpy as np

__all__ = ["ConstantVelocity", "CV_WINDOW_S"]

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
