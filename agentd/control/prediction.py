"""Prediction matrices of the single-integrator model x(k+1) = x(k) + T u(k) (4.1).

The stacked predictions (2.36) are X(k+1) = P_X x(k) + P_U U(k). Because A = I and
B = T I act on each axis alike, P_U = kron(M, I_3) with a scalar (Hp, Hu) matrix M.
The core works with M and with U as an (Hu, 3) array, which is the same thing
written without the Kronecker products.
"""

from __future__ import annotations

import importlib
import math
from typing import NamedTuple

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
    if shift + Hu <= L:  # all within the plan: a copy of those rows
        return U[shift : shift + Hu].copy()
    if shift < L:  # the rest of the plan, then its last input
        return np.concatenate([U[shift:], np.repeat(U[-1:], shift + Hu - L, axis=0)])
    return np.repeat(U[-1:], Hu, axis=0)


def rollout_plan(position_m: np.ndarray, U: np.ndarray, T: float, age: int, Hp: int) -> np.ndarray:
    """Positions of a neighbour at k, k+1, ..., k+Hp from its plan.

    position_m (3,) was measured ``age`` ticks ago, when it started applying U (L, 3) (last
    input held beyond the plan). Returns (Hp+1, 3): row 0 is the estimate at tick k.
    """
    steps = hold_plan(U, age + Hp, 0)  # inputs at k-age, ..., k+Hp-1
    path = position_m[None, :] + T * np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
    return path[age:]


def preload() -> None:
    """Import what the first model with a command lag needs (:func:`lag_step`'s matrix
    exponential, scipy.linalg: about 0.24 s to import). Imported on first use, it lands in
    the tick that learns the lag: a 0.19-0.57 s tick in flight, measured. A daemon calls
    this before it flies (agentd.runtime.daemon); the batch simulator need not."""
    importlib.import_module("scipy.linalg")


def lag_step(T: float, tau_cmd: float, tau_vel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """One tick of the vehicle's velocity response, exactly discretised for a held command.

    The command u passes two first-order lags in cascade: w' = (u - w) / tau_cmd (the
    attitude loop: how fast the tilt, and so the thrust's pull, follows the command) and
    v' = (w - v) / tau_vel, x' = v. With the state s = (v, w) per axis:
    s(k+1) = A s(k) + B u(k), x(k+1) = x(k) + C s(k) + D u(k). Returns (A (2, 2), B (2,),
    C (2,), D). tau_cmd = 0 is the first-order lag (w = u, its column zero); both 0 is the
    single integrator, v(k+1) = u(k) and x(k+1) = x(k) + T u(k). A lag only on the command
    (tau_vel = 0 < tau_cmd) is the same first-order lag and is taken as tau_vel.
    """
    if tau_vel <= 0.0:
        tau_cmd, tau_vel = 0.0, max(tau_cmd, 0.0)
    if tau_vel <= 0.0:
        return np.zeros((2, 2)), np.array([1.0, 0.0]), np.zeros(2), T
    if tau_cmd <= 0.0:
        a = math.exp(-T / tau_vel)
        cv = tau_vel * (1.0 - a)
        return np.array([[a, 0.0], [0.0, 0.0]]), np.array([1.0 - a, 0.0]), np.array([cv, 0.0]), T - cv
    # continuous (x, v, w, u) with u held: the exponential of the 4 x 4 generator
    from scipy.linalg import expm

    G = np.zeros((4, 4))
    G[0, 1] = 1.0
    G[1, 1], G[1, 2] = -1.0 / tau_vel, 1.0 / tau_vel
    G[2, 2], G[2, 3] = -1.0 / tau_cmd, 1.0 / tau_cmd
    Phi = expm(G * T)
    return Phi[1:3, 1:3].copy(), Phi[1:3, 3].copy(), Phi[0, 1:3].copy(), float(Phi[0, 3])


class LagPrediction(NamedTuple):
    """The stacked predictions of :func:`lag_prediction`, per axis, s0 = (v(k), w(k)) in m/s
    and U (Hu,) the inputs in m/s: positions x(k+t) - x(k) = F[t-1] s0 + M[t-1] U in m
    (t = 1..Hp), velocities v(k+t) = G[t] s0 + V[t] U and filtered commands
    w(k+t) = Gw[t] s0 + W[t] U in m/s (t = 0..Hp)."""

    M: np.ndarray  #: (Hp, Hu) s
    F: np.ndarray  #: (Hp, 2) s
    V: np.ndarray  #: (Hp + 1, Hu)
    G: np.ndarray  #: (Hp + 1, 2)
    W: np.ndarray  #: (Hp + 1, Hu)
    Gw: np.ndarray  #: (Hp + 1, 2)


def lag_prediction(T: float, Hp: int, Hu: int, tau_cmd: float, tau_vel: float) -> LagPrediction:
    """Stacked predictions (:class:`LagPrediction`) of the model of :func:`lag_step`, the
    last input held beyond Hu. Both lags 0 give the single integrator's M
    (:func:`input_to_position`)."""
    if T <= 0 or Hu < 1 or Hp < Hu:
        raise ValueError(f"need T > 0 and 1 <= Hu <= Hp; got T={T}, Hp={Hp}, Hu={Hu}")
    A, B, C, D = lag_step(T, tau_cmd, tau_vel)
    n = Hu + 2  # columns: the Hu inputs, then the free responses to v(k) = 1 and to w(k) = 1
    s = np.zeros((2, n))
    s[0, Hu], s[1, Hu + 1] = 1.0, 1.0
    x = np.zeros(n)
    M, F = np.zeros((Hp, Hu)), np.zeros((Hp, 2))
    V, G, W, Gw = np.zeros((Hp + 1, Hu)), np.zeros((Hp + 1, 2)), np.zeros((Hp + 1, Hu)), np.zeros((Hp + 1, 2))
    G[0], Gw[0] = s[0, Hu:], s[1, Hu:]
    for t in range(Hp):
        u = np.zeros(n)
        u[min(t, Hu - 1)] = 1.0  # the input column applied at step t
        x = x + C @ s + D * u
        s = A @ s + np.outer(B, u)
        M[t], F[t] = x[:Hu], x[Hu:]
        V[t + 1], G[t + 1] = s[0, :Hu], s[0, Hu:]
        W[t + 1], Gw[t + 1] = s[1, :Hu], s[1, Hu:]
    if tau_cmd <= 0.0 and tau_vel <= 0.0:
        M = input_to_position(T, Hp, Hu)  # the same, without rounding
    return LagPrediction(M, F, V, G, W, Gw)
