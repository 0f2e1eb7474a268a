"""Prediction matrices of the single-integrator model x(k+1) = x(k) + T u(k) (4.1).

The stacked predictions (2.36) are X(k+1) = P_X x(k) + P_U U(k). Because A = I and
B = T I act on each axis alike, P_U = kron(M, I_3) with a scalar (Hp, Hu) matrix M.
The core works with M and with U as an (Hu, 3) array, which is the same thing
written without the Kronecker products.
"""

from __future__ import annotations

import math

import numpy as np


def input_to_position(T: float, Hp: int, Hu: int) -> np.ndarray:
    """Scalar prediction matrix M of shape (Hp, Hu).

    Row t-1 (t = 1..Hp) gives x(k+t|k) - x(k) as a combination of u(k), ..., u(k+Hu-1):
    T for every input applied before step t, and the last input u(k+Hu-1) is held after
    the control horizon, so its column holds T * max(0, t - Hu + 1).
    """
    if T <= 0 or Hu < 1 or Hp < Hu:
        raise ValueError(f"need T > 0 and 1 <= Hu <= Hp; got T={T}, Hp={Hp}, Hu={Hu}")
    t = np.arange(1, Hp + 1)[:, None]  # (Hp, 1)
    s = np.arange(Hu)[None, :]  # (1, Hu)
    M = np.where(s <= t - 1, T, 0.0)
    M[:, Hu - 1] = T * np.maximum(0, t[:, 0] - Hu + 1)
    return M


def stacked_matrices(T: float, Hp: int, Hu: int, dim: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """The thesis's P_X (dim*Hp, dim) and P_U (dim*Hp, dim*Hu), step-major ordering.

    Only for tests and documentation: the controller uses :func:`input_to_position`.
    """
    M = input_to_position(T, Hp, Hu)
    eye = np.eye(dim)
    return np.kron(np.ones((Hp, 1)), eye), np.kron(M, eye)


def predict_positions(position_m: np.ndarray, M: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Predicted positions (Hp, 3) from x(k) (3,) and inputs U (Hu, 3)."""
    return position_m[None, :] + M @ U


def hold_plan(U: np.ndarray, Hu: int, shift: int) -> np.ndarray:
    """Inputs from ``shift`` steps into a plan on, length Hu, last input held.

    U: (L, 3) a plan whose row 0 was applied ``shift`` steps ago -> (Hu, 3).
    """
    L = U.shape[0]
    idx = np.minimum(np.arange(shift, shift + Hu), L - 1)
    return U[idx]


def rollout_plan(position_m: np.ndarray, U: np.ndarray, T: float, age: int, Hp: int) -> np.ndarray:
    """Positions of a neighbour at k, k+1, ..., k+Hp from its plan.

    position_m (3,) was measured ``age`` ticks ago, when it started applying U (L, 3) (last
    input held beyond the plan). Returns (Hp+1, 3): row 0 is the estimate at tick k.
    """
    steps = hold_plan(U, age + Hp, 0)  # inputs at k-age, ..., k+Hp-1
    path = position_m[None, :] + T * np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
    return path[age:]


def lagged_prediction(T: float, Hp: int, Hu: int, tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The single integrator behind a first-order velocity lag, exactly discretised.

    The vehicle's velocity v follows the held command u with time constant tau:
    v(k+1) = a v(k) + (1 - a) u(k), a = exp(-T/tau), and over one tick
    x(k+1) = x(k) + tau (1 - a) v(k) + (T - tau (1 - a)) u(k). Returns (M, F, V, G):
    positions x(k+t) = x(k) + F[t-1] v(k) + M[t-1] U (t = 1..Hp) and velocities
    v(k+t) = G[t] v(k) + V[t] U (t = 0..Hp), U (Hu,) per axis with its last input held.
    tau = 0 gives the plain integrator (M of :func:`input_to_position`, F = t T... no lag:
    F = 0 and v(k+t) = u(k+t-1)).
    """
    if tau <= 0:
        M = input_to_position(T, Hp, Hu)
        V = np.zeros((Hp + 1, Hu))
        for t in range(1, Hp + 1):
            V[t, min(t - 1, Hu - 1)] = 1.0
        return M, np.zeros(Hp), V, np.zeros(Hp + 1)
    a = math.exp(-T / tau)
    cv, cu = tau * (1.0 - a), T - tau * (1.0 - a)
    # simulate the free response (v0 = 1) and each input's unit response together
    n = Hu + 1
    v = np.zeros(n)
    v[Hu] = 1.0  # column Hu: the free response to v(k) = 1
    x = np.zeros(n)
    M, F = np.zeros((Hp, Hu)), np.zeros(Hp)
    V, G = np.zeros((Hp + 1, Hu)), np.zeros(Hp + 1)
    G[0] = 1.0
    for t in range(Hp):
        u = np.zeros(n)
        u[min(t, Hu - 1)] = 1.0  # input column applied at step t
        u[Hu] = 0.0
        x = x + cv * v + cu * u
        v = a * v + (1.0 - a) * u
        M[t], F[t] = x[:Hu], x[Hu]
        V[t + 1], G[t + 1] = v[:Hu], v[Hu]
    return M, F, V, G
