"""A QP with a fixed sparsity pattern, solved by OSQP and updated in place every tick.

OSQP keeps its factorisation's symbolic structure only while the sparsity patterns of P
and A stay the same. :class:`Pattern` records the structural entries once, including
entries whose value is zero now but may not be later, and maps a flat array of values in
the order they were declared (the "natural" order the controller fills) to the CSC
order OSQP expects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from .settings import SolverSettings


class Pattern:
    """Structural non-zeros of a sparse matrix, declared block by block."""

    def __init__(self, n_rows: int, n_cols: int):
        self.shape = (n_rows, n_cols)
        self._rows: list[np.ndarray] = []
        self._cols: list[np.ndarray] = []
        self.nnz = 0
        self._csc: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def add(self, rows: np.ndarray, cols: np.ndarray) -> slice:
        """Declare entries (rows[i], cols[i]); returns their slice in the natural value array."""
        rows = np.asarray(rows, dtype=np.int64).ravel()
        cols = np.asarray(cols, dtype=np.int64).ravel()
        if rows.shape != cols.shape:
            raise ValueError("rows and cols differ in length")
        if rows.size and (rows.min() < 0 or rows.max() >= self.shape[0] or cols.min() < 0 or cols.max() >= self.shape[1]):
            raise ValueError("pattern entry outside the matrix")
        self._rows.append(rows)
        self._cols.append(cols)
        start = self.nnz
        self.nnz += rows.size
        self._csc = None
        return slice(start, self.nnz)

    def csc_structure(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(indices, indptr, perm) with csc_data = natural_values[perm]."""
        if self._csc is None:
            rows = np.concatenate(self._rows) if self._rows else np.zeros(0, np.int64)
            cols = np.concatenate(self._cols) if self._cols else np.zeros(0, np.int64)
            perm = np.lexsort((rows, cols))
            if perm.size > 1:
                key = cols[perm] * self.shape[0] + rows[perm]
                if np.any(np.diff(key) == 0):
                    raise ValueError("duplicate entry in sparsity pattern")
            indptr = np.zeros(self.shape[1] + 1, dtype=np.int64)
            np.add.at(indptr, cols + 1, 1)
            self._csc = (rows[perm], np.cumsum(indptr), perm)
        return self._csc

    def matrix(self, natural_values: np.ndarray) -> sp.csc_matrix:
        indices, indptr, perm = self.csc_structure()
        return sp.csc_matrix((natural_values[perm], indices, indptr), shape=self.shape)

    def to_csc_order(self, natural_values: np.ndarray) -> np.ndarray:
        return natural_values[self.csc_structure()[2]]


@dataclass(frozen=True)
class QpSolution:
    x: np.ndarray | None  #: primal solution, None when it must not be used (the caller brakes)
    status_val: int  #: OSQP status code (1 solved, 2 solved inaccurate, ...)
    status: str
    iterations: int
    run_time_s: float
    primal_residual: float = float("nan")


_LIMITS = {7: "maximum iterations reached", 8: "run time limit reached"}


class OsqpQp:
    """min 1/2 x'Px + q'x  s.t.  l <= Ax <= u, with fixed patterns of P (upper) and A."""

    def __init__(self, P: Pattern, A: Pattern, settings: SolverSettings):
        if P.shape[0] != P.shape[1] or P.shape[1] != A.shape[1]:
            raise ValueError("P must be n x n and A m x n")
        self.P, self.A = P, A
        self.n, self.m = A.shape[1], A.shape[0]
        self._settings = settings
        self._solver: osqp.OSQP | None = None

    @property
    def is_set_up(self) -> bool:
        """True once OSQP holds the problem (after the first solve)."""
        return self._solver is not None

    def solve(
        self,
        P_vals: np.ndarray,
        q: np.ndarray,
        A_vals: np.ndarray,
        l: np.ndarray,
        u: np.ndarray,
        x0: np.ndarray | None = None,
        *,
        update_P: bool = True,
        update_A: bool = True,
    ) -> QpSolution:
        """Solve with the given values (natural order). ``update_P``/``update_A`` False
        skips writing an unchanged matrix, which spares OSQP a refactorisation."""
        if np.any(l > u):
            # OSQP would print and silently keep the old bounds: refuse instead.
            return QpSolution(None, -100, "lower bound above upper bound", 0, 0.0)
        if self._solver is None:
            s = self._settings
            self._solver = osqp.OSQP()
            self._solver.setup(
                self.P.matrix(P_vals),
                q,
                self.A.matrix(A_vals),
                l,
                u,
                verbose=False,
                warm_starting=True,
                polishing=False,
                eps_abs=s.eps_abs,
                eps_rel=s.eps_rel,
                max_iter=s.max_iter,
                check_termination=s.check_termination,
                rho=s.rho,
                alpha=s.alpha,
                time_limit=s.time_limit_s if s.time_limit_s > 0 else 1e10,
                eps_prim_inf=1e-7,  # a false "infeasible" on a feasible QP (the shifted plan always is) costs a tick
            )
        else:
            kwargs: dict = {"q": q, "l": l, "u": u}
            if update_P:
                kwargs["Px"] = self.P.to_csc_order(P_vals)
            if update_A:
                kwargs["Ax"] = self.A.to_csc_order(A_vals)
            self._solver.update(**kwargs)
        if x0 is not None:
            self._solver.warm_start(x=x0)
        r = self._solver.solve(raise_error=False)
        status_val = int(r.info.status_val)
        pri = float(r.info.prim_res)
        x = None
        s = self._settings
        # the one place that decides whether an answer may be flown; None means brake
        usable = (
            status_val == 1
            or (status_val == 2 and s.accept_inaccurate)
            or (status_val in _LIMITS and pri <= s.accept_residual)
        )
        if usable and r.x is not None and np.all(np.isfinite(r.x)):
            x = np.array(r.x)
        return QpSolution(x, status_val, str(r.info.status), int(r.info.iter), float(r.info.run_time), pri)
