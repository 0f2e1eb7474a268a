"""Tracking weights from a time constant, so that a mission behaves alike on any clock.

The cost sum_t beta |e(k+t)|^2 + gamma sum_s |u(k+s)|^2 depends on T through the
prediction matrix M: the same (beta, gamma) at T = 0.01 and T = 0.1 gives closed loops
that converge at very different rates (the thesis retimes its weights by hand). Here the
user gives the rate instead, as a time constant tau (s), and beta follows.

Away from the input bounds and the safety rows, the first input of the plan is linear in
the tracking error, u(k) = -kappa e(k), for a target that does not move (a predefined
path's end, or the decentralized consensus reference). The closed loop is then
e(k+1) = (1 - T kappa) e(k), a first-order decay with time constant 1/kappa. We choose
gamma = 1 (only the ratio matters: the controller normalises its objective) and the beta
at which kappa = 1/tau, by bisection: kappa grows monotonically with beta/gamma
(:func:`weights_for_time_constant`).

A distributed agent's reference moves with its neighbours' plans, and its own plan moves
it: there the closed loop of a whole fleet is flown instead (:func:`consensus_share_weight`).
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


def still_target_share_weight(T: float, Hp: int, Hu: int, Hw: int, tau_s: float, n_consensus: int, *,
                              at_rest: bool = False) -> float:
    """beta (gamma = 1) for a distributed agent with ``n_consensus`` consensus neighbours
    held still: its tracking term is a^2 |(z - m) + M U|^2 (a = n / (n + 1), m the
    neighbours' mean), so the beta of a still target for tau / a, divided by a^2, gives
    u(k) = -(z - q) / tau. Used once the model lags (see :func:`consensus_share_weight`)."""
    a = n_consensus / (n_consensus + 1.0)
    return weights_for_time_constant(T, Hp, Hu, Hw, tau_s / a, at_rest=at_rest) / (a * a)


def _fleet_time_to_1_over_e_s(T: float, Hp: int, Hu: int, Hw: int, beta: float, alpha: float, at_rest: bool,
                         smooth_factor: float, span_s: float = 8.0) -> float:
    """The time (s) the formation error of a fully connected fleet of distributed agents
    takes to fall to 1/e, flown with the unconstrained plans of weight ``beta`` (gamma =
    1); inf when it does not within ``span_s``.

    The fleet is symmetric about its centroid, each agent's error e = z - centroid. A
    neighbour's predicted virtual positions come from its plan of the last tick, and the
    errors of all agents sum to zero, so the neighbours' predictions sum to minus this
    agent's own shifted plan: the tracking term of step t is c_t + a M_t U with
    c_t = e + (1 - a) M_t S, S the agent's previous plan shifted by one step and a =
    n / (n + 1). The plan is linear in (e, S, the last command), which makes the closed
    loop a small linear recursion."""
    M = input_to_position(T, Hp, Hu)  # (Hp, Hu)
    m = Hu - 1 if at_rest else Hu  # free inputs: the last is zero at rest
    Mr = M[:, :m]  # (Hp, m)
    w = np.zeros(Hp)
    w[Hw - 1 :] = beta
    MtW = Mr.T * w[None, :]
    H = alpha * alpha * (MtW @ Mr) + np.eye(m)
    lam = beta * alpha * alpha * smooth_factor  # move suppression, scaled as the controller scales it
    D = np.eye(m) - np.eye(m, k=-1)
    if lam > 0:
        H = H + lam * (D.T @ D)
    Hinv = np.linalg.inv(H)
    # U (m,) = k_e e + K_s S + k_u u_last, per axis (the fleet's error along one axis, m)
    k_e = -alpha * Hinv @ (MtW @ np.ones(Hp))  # (m,)
    K_s = -alpha * (1.0 - alpha) * Hinv @ (MtW @ M)  # (m, Hu)
    k_u = lam * Hinv[:, 0] if lam > 0 else np.zeros(m)  # (m,)
    e, S, u_last = 1.0, np.zeros(Hu), 0.0  # error (m), shifted plan (Hu,) and last command (m/s)
    prev = 1.0
    for k in range(int(math.ceil(span_s / T)) + 1):
        U = np.zeros(Hu)
        U[:m] = k_e * e + K_s @ S + k_u * u_last
        u_last = U[0]
        S = np.concatenate([U[1:], U[-1:]])
        prev, e = e, e + T * U[0]
        if abs(e) <= 1.0 / math.e:
            if e <= 0 or prev <= 1.0 / math.e:
                return (k + 1) * T
            # interpolate the crossing on log e between the two ticks
            frac = (math.log(prev) + 1.0) / (math.log(prev) - math.log(e))
            return (k + frac) * T
    return math.inf


@functools.lru_cache(maxsize=256)
def consensus_share_weight(T: float, Hp: int, Hu: int, Hw: int, tau_s: float, n_consensus: int, *,
                           at_rest: bool = False, smooth_factor: float = 0.0) -> float:
    """beta (gamma = 1) for a distributed agent with ``n_consensus`` consensus neighbours:
    the formation error of a fully connected fleet of n + 1 such agents falls to 1/e in
    ``tau_s``, flown without constraints on the kinematic point with one-tick-old plans
    (:func:`_fleet_time_to_1_over_e_s`), whatever T, the horizon and the fleet's size.

    Its reference is the mean of its own and its neighbours' virtual positions, whose
    plans move them too: the beta of a still target (:func:`weights_for_time_constant`)
    came out too weak, the more so the shorter the horizon (a pair at T = 0.01 closed at
    0.54 of the rate asked, at T = 0.1 at about 0.7). ``smooth_factor`` (s^2) is the
    controller's move-suppression factor, (smoothing_s^2 / T)^2. The smallest beta that is fast
    enough (a coarse scan upwards, then bisection); the fastest beta of the scan when the
    rate is out of reach."""
    a = n_consensus / (n_consensus + 1.0)

    def t_of(log_beta: float) -> float:
        return _fleet_time_to_1_over_e_s(T, Hp, Hu, Hw, math.exp(log_beta), a, at_rest, smooth_factor, 3.0 * tau_s + 2.0 * T)

    # the closed loop slows as beta falls, but it is not monotone upwards: anticipating its
    # neighbours' plans a pair overshoots and goes unstable at large beta. So: the first
    # beta on a coarse grid from below that is fast enough, then bisection below it.
    grid = np.arange(math.log(BETA_RANGE[0]), math.log(BETA_RANGE[1]) + 1e-9, 0.5)
    times = []
    for i, lb in enumerate(grid):
        times.append(t_of(lb))
        if times[-1] <= tau_s:
            break
    else:  # out of reach: the fastest beta of the grid
        return math.exp(grid[int(np.argmin(times))])
    if i == 0:
        return BETA_RANGE[0]
    lo, hi = grid[i - 1], grid[i]
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if t_of(mid) > tau_s:
            lo = mid
        else:
            hi = mid
    return math.exp(hi)
