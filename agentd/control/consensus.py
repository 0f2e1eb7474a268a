"""Graph helpers and the predefined consensus path (4.2).

Graphs are given as, for each agent, the indices of the agents it listens to
(whose data it receives): N_i. The Laplacian (2.4.1) has L[i, i] = |N_i| and
L[i, j] = -1 for j in N_i.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .errors import InvalidSettings


def laplacian(listens_to: Sequence[Sequence[int]]) -> np.ndarray:
    n = len(listens_to)
    L = np.zeros((n, n))
    for i, nbrs in enumerate(listens_to):
        for j in nbrs:
            L[i, j] -= 1.0
            L[i, i] += 1.0
    return L


def euler_consensus_stable(T: float, listens_to: Sequence[Sequence[int]]) -> tuple[bool, float]:
    """Whether r(k+1) = (I - T L) r(k) converges: every eigenvalue of T L inside the disc
    |1 - T lambda| < 1 apart from the zero eigenvalue (for symmetric L: T lambda_max < 2).

    Returns (stable, spectral radius of I - T L restricted to the non-zero eigenvalues).
    """
    lam = np.linalg.eigvals(laplacian(listens_to))
    nonzero = lam[np.abs(lam) > 1e-9]
    if nonzero.size == 0:
        return True, 0.0
    rho = float(np.max(np.abs(1.0 - T * nonzero)))
    return rho < 1.0, rho


class ConsensusPath:
    """Reference paths r_i(k) of the virtual agents from Euler-integrated consensus (4.2).

    Every agent integrates the whole graph from the mission's initial positions, so the
    path is deterministic and the same on every machine. r_i(0) = x_i(0) - d_i. The paths
    are computed on demand and cached; beyond ``max_steps`` the last value is held.
    """

    def __init__(
        self,
        T: float,
        starts_m: np.ndarray,
        offsets_m: np.ndarray,
        listens_to: Sequence[Sequence[int]],
        max_steps: int = 100_000,
    ):
        stable, rho = euler_consensus_stable(T, listens_to)
        if not stable:
            raise InvalidSettings(
                "controller.T",
                f"Euler consensus of the predefined path diverges (spectral radius {rho:.3f} >= 1); "
                "reduce T below 2 / lambda_max(L)",
            )
        self._step = np.eye(len(listens_to)) - T * laplacian(listens_to)  # (N, N)
        self._r = [np.asarray(starts_m, float) - np.asarray(offsets_m, float)]  # list of (N, 3)
        self._max = max_steps

    def at(self, k: int) -> np.ndarray:
        """All virtual references at step k: (N, 3)."""
        k = min(max(k, 0), self._max)
        while len(self._r) <= k:
            self._r.append(self._step @ self._r[-1])
        return self._r[k]

    def window(self, agent: int, k: int, Hp: int) -> np.ndarray:
        """r_agent(k+1), ..., r_agent(k+Hp): (Hp, 3)."""
        return np.array([self.at(k + t)[agent] for t in range(1, Hp + 1)])
