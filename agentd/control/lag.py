"""Learning how a vehicle's velocity follows its commands, from the measured velocity.

The model (:func:`agentd.control.prediction.lag_step`) is two first-order lags in
cascade, the command's (tau_cmd, the attitude loop) and the velocity's (tau_vel):
w' = (u - w) / tau_cmd, v' = (w - v) / tau_vel. tau_cmd = 0 is the first-order lag;
both 0 is the kinematic point, v = u.

Why two: a quadrotor's velocity loop acts through its tilt, so its response to a step
of the command starts slowly and then catches up (the 12-state model of `--plant
dynamic` has three poles at 10 rad/s). The best first-order lag for it predicts a 1 s
horizon to 0.086 m (p95, commands that change every few ticks); two lags in cascade,
0.15 s each, to 0.030 m. What the model misses becomes the planes' tube
(:attr:`agentd.control.mpc.AgentController.tracking_error_m`), so the better model
leaves the fleet its room.

The fit is a bank of candidate pairs on a fixed grid, each one's one-tick prediction of
the measured velocity scored by its squared error, forgotten over about 5 s: the pair
with the least error is the model. A grid rather than a least-squares fit of the
discrete coefficients: every candidate is a vehicle that can exist (stable, unit gain,
no overshoot), the score is the error that matters (the velocity, hence the path, the
model predicts), and the filtered command w of each candidate is known exactly from the
commands alone. The kinematic point's exact answer (0, 0) is in the grid, so a plant
that flies its commands learns no lag at all.

Pure math: no clock, no I/O.
"""

from __future__ import annotations

import functools
import math

import numpy as np


#: the command's lag (the attitude loop), s: 0 and 8 steps to 0.4 s
TAU_CMD_GRID_S = (0.0, 0.02, 0.04, 0.07, 0.1, 0.15, 0.2, 0.3, 0.4)
LAG_TAU_MAX_S = 1.0  #: the largest velocity lag in the grid (s)
#: the velocity's lag, s: 40 steps from 0.02 s to LAG_TAU_MAX_S, geometric (10 % apart)
TAU_VEL_GRID_S = tuple(float(t) for t in np.geomspace(0.02, LAG_TAU_MAX_S, 40))
LAG_FIT_EXCITATION = 0.05  #: sum of squared (velocity - command) (m/s)^2, forgotten, before the fit is used
LAG_FIT_MIN_S = 0.3  #: and at least this long (and 3 samples) of consecutive ticks
LAG_FIT_FORGET_S = 5.0  #: the fit's memory (s)
LAG_SWITCH_GAIN = 0.9  #: the model changes when a candidate's score is below this fraction of the model's


@functools.lru_cache(maxsize=16)
def _bank(T: float) -> tuple[tuple[tuple[float, float], ...], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The candidates at period T (s): their pairs (tau_cmd, tau_vel) in s, the
    coefficients of the velocity's one-tick step v(k+1) = a_vv v(k) + a_vw w(k) + b_v u(k),
    each (n,), and each pair's index into TAU_CMD_GRID_S (n,); read-only, the same for every
    controller at this T. The first row of :func:`agentd.control.prediction.lag_step` in
    closed form (its matrix exponentials took 0.5 s for the bank; tests/test_lag.py holds
    the two to each other)."""
    pairs = ((0.0, 0.0),) + tuple((tc, tv) for tc in TAU_CMD_GRID_S for tv in TAU_VEL_GRID_S)
    tc = np.array([p[0] for p in pairs])
    tv = np.array([p[1] for p in pairs])
    # closed forms of lag_step's first row: v(T) from v(0) = 1 is exp(-T/tv); from w(0) = 1
    # (w decaying with tc) it is tc (exp(-T/tc) - exp(-T/tv)) / (tc - tv), (T/tv) exp(-T/tv)
    # at tc = tv; and a held u of 1 from rest gives the rest of the unit gain
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        a_vv = np.where(tv > 0, np.exp(-T / np.where(tv > 0, tv, 1.0)), 0.0)
        e_c = np.where(tc > 0, np.exp(-T / np.where(tc > 0, tc, 1.0)), 0.0)
        same = np.isclose(tc, tv, rtol=1e-9, atol=0.0)
        a_vw = np.where(tc > 0, np.where(same, (T / np.where(tv > 0, tv, 1.0)) * a_vv,
                                          tc * (e_c - a_vv) / np.where(same, 1.0, tc - tv)), 0.0)
    b_v = 1.0 - a_vv - a_vw
    tc_index = np.array([TAU_CMD_GRID_S.index(p[0]) for p in pairs])
    for a in (a_vv, a_vw, b_v, tc_index):
        a.setflags(write=False)
    return pairs, a_vv, a_vw, b_v, tc_index


class LagFit:
    """The candidate bank (see the module docstring) for one controller at period ``T``.

    :meth:`sample` adds one tick (the measured velocity before and after the command
    flown over it); :meth:`best` is the pair to use, or None while the fit has seen too
    little; :meth:`w` is a candidate's filtered command now (3,), which the model's free
    response needs."""

    def __init__(self, T: float):
        self.T = float(T)
        # the filtered command depends on tau_cmd alone: one state per grid value, _tc_index its row per pair
        self.pairs, self._a_vv, self._a_vw, self._b_v, self._tc_index = _bank(self.T)
        self._pair_index = {p: j for j, p in enumerate(self.pairs)}
        self._a_w = np.array([math.exp(-self.T / tc) if tc > 0 else 0.0 for tc in TAU_CMD_GRID_S])  # (m,)
        self._w = np.zeros((len(TAU_CMD_GRID_S), 3))  # (m, 3) m/s: w of each tau_cmd, world ENU
        self._score = np.zeros(len(self.pairs))  # forgotten sum of squared one-tick velocity errors, (m/s)^2
        self._excitation = 0.0
        self._samples = 0
        self._forget = math.exp(-self.T / LAG_FIT_FORGET_S)
        self._min_samples = max(3, int(math.ceil(LAG_FIT_MIN_S / self.T - 1e-9)))
        # the bank's one-tick predictions as two products: (a_vv, b_v) on (v, u), and a_vw
        # on each candidate's own w (a one-hot (n, m) on the m command lags' w)
        self._vu = np.stack([self._a_vv, self._b_v], axis=1)  # (n, 2)
        self._w_of = np.zeros((len(self.pairs), len(TAU_CMD_GRID_S)))  # (n, m)
        self._w_of[np.arange(len(self.pairs)), self._tc_index] = self._a_vw
        self._keep_w = self._a_w[:, None]  # (m, 1)
        self._take_u = (1.0 - self._a_w)[:, None]

    def sample(self, v_before: np.ndarray, v_after: np.ndarray, u: np.ndarray) -> None:
        """One tick: the vehicle's velocity v_before (3,) when the command u (3,) was sent,
        v_after (3,) one tick later. Scored over x and y (the vertical loop of a
        quadrotor is another one); every w advances over all three axes."""
        vu = np.array([v_before[:2], u[:2]])  # (2, 2): rows v and u, x-y
        err = self._vu @ vu + self._w_of @ self._w[:, :2] - v_after[:2]  # (n, 2): each candidate's prediction error
        lam = self._forget
        self._score = lam * self._score + np.einsum("ij,ij->i", err, err)
        d = (v_before - u)[:2]
        self._excitation = lam * self._excitation + float(d @ d)
        self._samples += 1
        self._w = self._keep_w * self._w + self._take_u * u

    def restart(self, v: np.ndarray) -> None:
        """After a gap in the ticks (the commands flown in between unknown): every w is
        taken as the velocity, as in steady flight, and the count of consecutive ticks
        starts again; the scores are kept."""
        self._w[:] = np.asarray(v, float)[None, :]
        self._samples = 0

    def w(self, tau_cmd: float) -> np.ndarray:
        """The filtered command (3,) m/s of the candidates with this command lag, now."""
        return self._w[TAU_CMD_GRID_S.index(tau_cmd)].copy() if tau_cmd in TAU_CMD_GRID_S else np.zeros(3)

    def score(self, pair: tuple[float, float]) -> float:
        j = self._pair_index.get(pair)
        return math.inf if j is None else float(self._score[j])

    def best(self, current: tuple[float, float]) -> tuple[float, float] | None:
        """The pair to fly from now on: the best candidate when the fit has seen enough
        and it beats ``current`` by LAG_SWITCH_GAIN (no flapping between near-equals),
        else None (keep the model)."""
        if self._excitation < LAG_FIT_EXCITATION or self._samples < self._min_samples:
            return None
        j = int(np.argmin(self._score))
        if self.pairs[j] == current or not self._score[j] < LAG_SWITCH_GAIN * self.score(current):
            return None
        return self.pairs[j]
