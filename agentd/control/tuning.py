"""Tracking weights from a time constant, so that a mission behaves alike on any clock.

The cost sum_t beta |e(k+t)|^2 + gamma sum_s |u(k+s)|^2 depends on T through the
prediction matrix M: the same (beta, gamma) at T = 0.01 and T = 0.1 gives closed loops
that converge at very different rates (the thesis retimes its weights by hand). Here the
user gives the rate instead, as a time constant tau (s), and beta follows.

Away from the input bounds and the safety rows, the first input of the plan is linear in
the tracking error, u(k) = -kappa e(k), for a target that does not move (a predefined
path's end, or the consensus reference seen by one agent). The closed loop is then
e(k+1) = (1 - T kappa) e(k), a first-order decay with time constant 1/kappa. We choose
gamma = 1 (only the ratio matters: the controller normalises its objective) and the beta
at which kappa = 1/tau, by bisection: kappa grows monotonically with beta/gamma.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from .prediction import input_to_position

BETA_RANGE = (1e-6, 1e8)  #: the bisection's bracket on beta (gamma = 1)


def first_input_gain(T: float, Hp: int, Hu: int, Hw: int, beta: float, gamma: float, *, at_rest: bool = False) -> float:
    """kappa (1/s): the unconstrained plan's first input is -kappa times a constant error.

    ``at_rest``: the plan's last input is fixed to zero (the planes formulation's terminal
    condition), which the calibration must see too."""
    M = input_to_position(T, Hp, Hu)
    if at_rest:
        M = M[:, : Hu - 1]
    w = np.zeros(Hp)
    w[Hw - 1 :] = beta
    H = (M.T * w) @ M + gamma * np.eye(M.shape[1])
    g = (M.T * w) @ np.ones(Hp)
    return float(np.linalg.solve(H, g)[0])


@functools.lru_cache(maxsize=256)
def weights_for_time_constant(T: float, Hp: int, Hu: int, Hw: int, tau_s: float, *, at_rest: bool = False) -> float:
    """beta (with gamma = 1) at which the unconstrained closed loop decays with time
    constant ``tau_s``; the nearest end of :data:`BETA_RANGE` when that rate is out of
    reach (tau below about one tick, or beyond what the horizon can express)."""
    want = 1.0 / tau_s
    lo, hi = math.log(BETA_RANGE[0]), math.log(BETA_RANGE[1])

    def gain(log_beta: float) -> float:
        return first_input_gain(T, Hp, Hu, Hw, math.exp(log_beta), 1.0, at_rest=at_rest)

    if gain(hi) <= want:
        return BETA_RANGE[1]
    if gain(lo) >= want:
        return BETA_RANGE[0]
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if gain(mid) < want:
            lo = mid
        else:
            hi = mid
    return math.exp(0.5 * (lo + hi))


def consensus_share_weight(T: float, Hp: int, Hu: int, Hw: int, tau_s: float, n_consensus: int, *, at_rest: bool = False) -> float:
    """beta (gamma = 1) for a distributed agent with ``n_consensus`` consensus neighbours.

    Its reference is the mean q of its own and its neighbours' virtual positions, and its
    own plan moves that mean: the tracking term is |c + a M U|^2 with a = n / (n + 1) and
    c = a (z - m), m the neighbours' mean. That is a^2 |(z - m) + M U|^2: the agent
    tracks m with the weight a^2 beta. Solving beta for the time constant tau / a on m and
    dividing it by a^2 gives u(k) = -(z - q) / tau = -a (z - m) / tau whatever the horizon:
    the formation error of a fully connected fleet then decays with time constant tau, at
    any T and fleet size. (With the beta of a still target, the first-input gain came out
    a times too small at short horizons, where it grows about linearly with beta: 0.54
    of the asked rate for a pair at T = 0.01, 1.0 at T = 0.1, where it grows as sqrt(beta).)"""
    a = n_consensus / (n_consensus + 1.0)
    return weights_for_time_constant(T, Hp, Hu, Hw, tau_s / a, at_rest=at_rest) / (a * a)
