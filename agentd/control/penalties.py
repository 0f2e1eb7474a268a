"""Soft penalties of the thesis, linearised for the QP (4.11-4.14, 4.17-4.19, 4.32-4.39).

With h^2(U) = ||X_i(U) - X~_j||^2 / Hp the mean squared distance over the horizon to a
target j (horizontal for avoidance, 3D for connectivity) and a = X_i(U0) - X~_j
(Hp, C) at the linearisation point U0:

  avoidance      rho(h) = k_d / (h - D)^2,  grad_U rho = -k_rho M'a,  k_rho = 2 k_d / (Hp h (h - D)^3)
  connectivity   tau(h) = k_c / (h - E)^2,  grad_U tau = -k_tau M'a,  k_tau = 2 k_c / (Hp h (h - E)^3)

The Hessian of either is k [c/(Hp h) (M'a)(M'a)' - M'M] with c = 1/h + 3/(h - L) (L = D or
E): the thesis's (4.14). Its -k M'M part is negative definite for avoidance (k > 0), so
only the rank-one part is offered, and only where its coefficient is >= 0.

Near the singular distance the gain is taken at a clamped distance (at least ``eps``
away from D, or below E) and capped, so a bad state never produces an infinite term.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PenaltyTerms:
    grad: np.ndarray  #: (Hu, C) gradient at U0, summed over targets: add to f
    gain: np.ndarray  #: (J,) k_rho or k_tau per target (after clamping and capping)
    rank_one: np.ndarray  #: (J,) coefficient c_j of c_j g_j g_j', g_j = M'a_j (0 where not PSD)
    Mta: np.ndarray  #: (J, Hu, C) M'a_j


def _terms(M, a, h_eff, limit, k: float, cap: float, Mta: np.ndarray | None) -> PenaltyTerms:
    Hp = M.shape[0]
    gain = 2.0 * k / (Hp * h_eff * (h_eff - limit) ** 3)
    gain = np.clip(gain, -cap, cap)
    if Mta is None:
        Mta = M.T @ a  # (J, Hu, C)
    grad = -np.tensordot(gain, Mta, axes=1)
    coef = gain / (Hp * h_eff) * (1.0 / h_eff + 3.0 / (h_eff - limit))
    return PenaltyTerms(grad, gain, np.maximum(coef, 0.0), Mta)


def mean_distance(a: np.ndarray) -> np.ndarray:
    """h = sqrt(||a_j||^2 / Hp) for a (J, Hp, C) -> (J,)."""
    return np.sqrt((a * a).sum(axis=(1, 2)) / a.shape[1])


def avoidance_penalty(
    M: np.ndarray, a: np.ndarray, D: np.ndarray, k_d: float, eps: float, cap: float, Mta: np.ndarray | None = None
) -> PenaltyTerms:
    """rho = k_d / (h - D)^2 per target; ``D`` (J,) may differ per target (obstacle radii).

    ``Mta`` (J, Hu, C), if the caller has it already, is M'a."""
    h_eff = np.maximum(mean_distance(a), D + eps)
    return _terms(M, a, h_eff, D, k_d, cap, Mta)


def connectivity_penalty(
    M: np.ndarray, a: np.ndarray, E: float, k_c: float, eps: float, cap: float, Mta: np.ndarray | None = None
) -> PenaltyTerms:
    """tau = k_c / (h - E)^2 per graph neighbour; pulls towards the neighbour as h -> E."""
    h_eff = np.clip(mean_distance(a), eps, E - eps)
    return _terms(M, a, h_eff, np.full(a.shape[0], E), k_c, cap, Mta)
