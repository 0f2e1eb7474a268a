"""A QP with a fixed sparsity pattern, solved every tick and updated in place.

OSQP keeps its factorisation's symbolic structure only while the sparsity patterns of P
and A stay the same. :class:`Pattern` records the structural entries once, including
entries whose value is zero now but may not be later, and maps a flat array of values in
the order they were declared (the "natural" order the controller fills) to the CSC
order OSQP expects.

Backends. Every solver class here has the interface of :class:`OsqpQp` (constructor
``(P, A, settings)``, ``is_set_up``, ``solve(...) -> QpSolution``) and reports OSQP's
status codes, so the controller cannot tell them apart: ``osqp`` (ADMM, sparse),
``daqp`` (dual active set, dense), ``proxsuite`` (ProxQP, proximal augmented
Lagrangian, dense) and ``piqp`` (proximal interior point, dense). :func:`make_qp` builds
the one that ``settings.backend`` names; :func:`installed_backends` lists those
importable here.
"""

from __future__ import annotations

import importlib.util
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .backends import BACKEND_MODULES, installed_backends
from .settings import SolverSettings
from .types import SolveStatus

if TYPE_CHECKING:  # imported where used: the dense backends never need them (a daemon starts faster)
    import osqp
    import scipy.sparse as sp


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

    def entries(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of every structural entry, in the natural order."""
        rows = np.concatenate(self._rows) if self._rows else np.zeros(0, np.int64)
        cols = np.concatenate(self._cols) if self._cols else np.zeros(0, np.int64)
        return rows, cols

    def matrix(self, natural_values: np.ndarray) -> sp.csc_matrix:
        """The values as a sparse matrix (SciPy imported here, not with the module)."""
        import scipy.sparse as sp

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
    #: which stage of a :class:`SlackSet` answered (1 no slack, 2 some, 3 the whole QP); 0 without one
    stage: int = 0

    @property
    def solve_status(self) -> SolveStatus:
        """What the controller reports of a usable answer (``x`` not None): solved, or
        solved inaccurately (which includes an iterate cut short by a limit); a failure is
        FALLBACK. The one place solver status codes become :class:`SolveStatus`."""
        if self.x is None:
            return SolveStatus.FALLBACK
        return SolveStatus.SOLVED if self.status_val == SOLVED else SolveStatus.SOLVED_INACCURATE

    @property
    def converged(self) -> bool:
        """The solver finished (solved, or solved inaccurately), rather than being cut short."""
        return self.status_val in (SOLVED, SOLVED_INACCURATE)


_LIMITS = {7: "maximum iterations reached", 8: "run time limit reached"}
SLACK_SET_ROUNDS = 8  #: stage-2 rounds of a SlackSet before the whole QP is solved

# OSQP's status codes (OSQP 1.x), which every backend reports; a failure OSQP has no code
# for is negative (as -100, "lower bound above upper bound")
SOLVED, SOLVED_INACCURATE, PRIMAL_INFEASIBLE, PRIMAL_INFEASIBLE_INACCURATE = 1, 2, 3, 4
DUAL_INFEASIBLE, MAX_ITER, TIME_LIMIT, NON_CONVEX, UNSOLVED = 5, 7, 8, 9, 11
NUMERICAL_ERROR = -101  #: the solver gave up for numerical reasons (a bad factorisation, cycling)
SOLVER_ERROR = -102  #: the solver refused the problem data or its settings


def usable(status_val: int, primal_residual: float, settings: SolverSettings) -> bool:
    """The one rule that decides whether an answer may be flown (else the caller brakes):
    solved; solved inaccurate when ``accept_inaccurate``; cut short by the iteration or time
    limit with a primal residual within ``accept_residual``."""
    return (
        status_val == SOLVED
        or (status_val == SOLVED_INACCURATE and settings.accept_inaccurate)
        or (status_val in _LIMITS and primal_residual <= settings.accept_residual)
    )


class OsqpQp:
    """min 1/2 x'Px + q'x  s.t.  l <= Ax <= u, with fixed patterns of P (upper) and A."""

    backend = "osqp"
    slack_set = None  #: the whole QP every solve (only DAQP has a SlackSet)

    def __init__(self, P: Pattern, A: Pattern, settings: SolverSettings):
        if P.shape[0] != P.shape[1] or P.shape[1] != A.shape[1]:
            raise ValueError("P must be n x n and A m x n")
        self.P, self.A = P, A
        self.n, self.m = A.shape[1], A.shape[0]
        self._settings = settings
        self._solver: osqp.OSQP | None = None  # set up, and osqp imported (with SciPy, ~0.2 s), at the first solve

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
            import osqp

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
        if usable(status_val, pri, self._settings) and r.x is not None and np.all(np.isfinite(r.x)):
            x = np.array(r.x)
        return QpSolution(x, status_val, str(r.info.status), int(r.info.iter), float(r.info.run_time), pri)


# --------------------------------------------------------------------------- dense backends


def _time_left_s(limit_s: float, t0: float) -> float | None:
    """Seconds left of a time limit of ``limit_s`` started at ``t0`` (time.perf_counter);
    None when there is no limit (``limit_s`` <= 0), <= 0 once it has run out."""
    return limit_s - (time.perf_counter() - t0) if limit_s > 0 else None


def _violation(*parts: tuple[np.ndarray, np.ndarray, np.ndarray] | None) -> float:
    """max(l - v, v - u, 0) over the parts (v, l, u) given (None: a part without rows)."""
    out = 0.0
    for part in parts:
        if part is not None and part[0].size:
            v, lo, hi = part
            out = max(out, float(np.maximum(lo - v, v - hi).max()))
    return out


def _identity_block(rows: np.ndarray, cols: np.ndarray, n: int) -> bool:
    """The entries of rows 0..n-1 are exactly the diagonal (i, i), i = 0..n-1: those rows
    are simple bounds on every variable (duplicates are rejected by the pattern)."""
    head = rows < n
    return int(head.sum()) == n and bool(np.all(rows[head] == cols[head]))


class _DenseLayout:
    """Where each natural value of P (upper triangle) and A goes in dense arrays (flat
    C-order indices, valid for either memory order through ``np.put``), computed once."""

    def __init__(self, P: Pattern, A: Pattern, *, simple_bounds: bool):
        n = A.shape[1]
        P.csc_structure()
        A.csc_structure()  # both refuse a duplicate entry
        pr, pc = P.entries()
        if np.any(pr > pc):
            raise ValueError("P must hold its upper triangle only (an entry below the diagonal was declared)")
        self.P_upper = pr * n + pc
        self.P_lower = pc * n + pr
        ar, ac = A.entries()
        #: rows 0..n-1 of A are the identity: given to the solver as simple bounds, not rows
        self.box = simple_bounds and _identity_block(ar, ac, n)
        self.r0 = n if self.box else 0  #: first row of A that is a general row
        self.mg = A.shape[0] - self.r0  #: general rows
        if self.box:
            head = np.flatnonzero(ar < n)
            self.box_sel = head[np.argsort(ar[head])]  #: natural index of entry (i, i)
            self.gen_sel = np.flatnonzero(ar >= n)
        else:
            self.box_sel = np.zeros(0, np.int64)
            self.gen_sel = np.arange(ar.size)
        self.G_flat = (ar[self.gen_sel] - self.r0) * n + ac[self.gen_sel]


class _DenseQp:
    """The common part of the dense backends: P and A written in place into preallocated
    dense arrays (only when their values changed), the bounds into preallocated vectors,
    and the same acceptance rule as :class:`OsqpQp`. The primal residual is computed
    here, max(l - Ax, Ax - u, 0) on the original rows, whatever the solver reports.

    When rows 0..n-1 of A are the identity (the controller's box bounds on every
    variable, checked at setup and on every solve that their values are 1) they go to the
    solver as simple bounds; otherwise every row is a general row."""

    backend = ""
    module = ""
    symmetric = True  #: the solver reads both triangles of P (else the upper one)
    order = "C"  #: memory order the solver takes its matrices in
    infinity = np.inf  #: what an infinite bound is given as
    slack_set = None  #: the whole QP every solve (DaqpQp may hold a SlackSet instead)

    def __init__(self, P: Pattern, A: Pattern, settings: SolverSettings):
        if P.shape[0] != P.shape[1] or P.shape[1] != A.shape[1]:
            raise ValueError("P must be n x n and A m x n")
        self.P, self.A = P, A
        self.n, self.m = A.shape[1], A.shape[0]
        self._settings = settings
        self._lib = importlib.import_module(self.module)
        self._allocate(simple_bounds=True)

    def _allocate(self, *, simple_bounds: bool) -> None:
        lay = self._lay = _DenseLayout(self.P, self.A, simple_bounds=simple_bounds)
        n = self.n
        self._H = np.zeros((n, n), order=self.order)
        self._G = np.zeros((lay.mg, n), order=self.order)
        self._f = np.zeros(n)
        self._lo = np.zeros(self.m)  # the bounds as the solver is given them
        self._hi = np.zeros(self.m)
        self._P_last = np.zeros(self.P.nnz)
        self._A_last = np.zeros(self.A.nnz)
        self._solver = None

    @property
    def is_set_up(self) -> bool:
        """True once the solver holds the problem (after the first solve)."""
        return self._solver is not None

    @property
    def simple_bounds(self) -> bool:
        """Rows 0..n-1 of A go to the solver as simple bounds on the variables."""
        return self._lay.box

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
        limit_s: float | None = None,
    ) -> QpSolution:
        """Solve with the given values (natural order), as :meth:`OsqpQp.solve`; ``limit_s``:
        this solve's time limit (s) instead of the setting's, where the backend has one."""
        t0 = time.perf_counter()
        if np.any(l > u):
            return QpSolution(None, -100, "lower bound above upper bound", 0, 0.0)
        lay = self._lay
        changed_A = self._solver is None or (update_A and not np.array_equal(A_vals, self._A_last))
        if changed_A and lay.box and not np.all(A_vals[lay.box_sel] == 1.0):
            self._allocate(simple_bounds=False)  # not simple bounds after all: rows from now on
            lay = self._lay
        first = self._solver is None
        new_P = first or (update_P and not np.array_equal(P_vals, self._P_last))
        if new_P:
            np.copyto(self._P_last, P_vals)
            np.put(self._H, lay.P_upper, P_vals)
            if self.symmetric:
                np.put(self._H, lay.P_lower, P_vals)
        new_A = changed_A  # (the first solve included)
        if new_A:
            np.copyto(self._A_last, A_vals)
            np.put(self._G, lay.G_flat, A_vals[lay.gen_sel])
        np.copyto(self._f, q)
        np.clip(l, -self.infinity, self.infinity, out=self._lo)
        np.clip(u, -self.infinity, self.infinity, out=self._hi)
        x, status_val, status, iters, run_time = self._run(new_P, new_A, x0, limit_s)
        if run_time is None:
            run_time = time.perf_counter() - t0
        finite = x is not None and math.isfinite(float(x.sum()))  # (a sum that overflows is no usable plan either)
        pri = self._violation(x, l, u) if finite else float("inf")
        if not (finite and usable(status_val, pri, self._settings)):
            x = None
        return QpSolution(x, status_val, status, iters, float(run_time), pri)

    def _violation(self, x: np.ndarray, l: np.ndarray, u: np.ndarray) -> float:
        """max(l - Ax, Ax - u, 0) over every row of A."""
        lay, n = self._lay, self.n
        box = (x, l[:n], u[:n]) if lay.box else None
        rows = (self._G @ x, l[lay.r0 :], u[lay.r0 :]) if lay.mg else None
        return _violation(box, rows)

    def _run(self, new_P: bool, new_A: bool, x0: np.ndarray | None, limit_s: float | None):
        """Hand the solver the new data and solve: (x, status_val, status, iterations,
        run_time_s or None for the wall time of the whole solve call). ``limit_s``: this
        solve's time limit (s), None for the setting's."""
        raise NotImplementedError


class DaqpQp(_DenseQp):
    """DAQP, a dual active-set method on the dense problem.

    Infinite bounds are given as 1e30 (DAQP's own infinity), rows with l == u as equality
    constraints (sense 5: active and immutable). The workspace is set up once and then
    updated: only the parts whose values changed are handed over, so an unchanged P
    keeps its factorisation. Warm start: DAQP starts every solve from the working set
    (the active constraints) of the last one, the natural warm start of an active-set
    method; ``x0`` seeds the working set of the first solve only (DAQP takes a primal start
    at setup alone). When the set of equality rows changes, the constraint types are
    handed over again with the last solve's active constraints marked active (from the
    signs of its multipliers), so the warm start survives; should DAQP refuse that working
    set, the solve is repeated from the equalities alone. ``max_iter`` is DAQP's iteration
    limit (one active-set change each), ``time_limit_s`` its time limit; its primal
    tolerance is its own (1e-6)."""

    backend = module = "daqp"
    infinity = 1e30

    _STATUS = {
        1: (SOLVED, "solved"),
        2: (SOLVED_INACCURATE, "solved, soft constraints violated"),
        -1: (PRIMAL_INFEASIBLE, "primal infeasible"),
        -2: (NUMERICAL_ERROR, "cycling detected"),
        -3: (DUAL_INFEASIBLE, "unbounded"),
        -4: (MAX_ITER, "maximum iterations reached"),
        -5: (NON_CONVEX, "problem non convex"),
        -6: (NUMERICAL_ERROR, "initial working set overdetermined"),
        -7: (TIME_LIMIT, "run time limit reached"),
        -8: (SOLVER_ERROR, "unsupported problem"),
    }

    def __init__(self, P: Pattern, A: Pattern, settings: SolverSettings, slacks: np.ndarray | None = None):
        super().__init__(P, A, settings)
        self._limited = False  # the model holds a time limit other than the setting's
        #: the exact-penalty slack columns solved a few at a time, else None: with settings.slack_set,
        #: when they are at least as many as the other columns (DAQP's update grows with the square
        #: of the width, so leaving them out then saves three quarters of it or more; with fewer,
        #: the stages' own bookkeeping and the cold solves of stage 2 cost about what they save)
        many = slacks is not None and len(slacks) >= self.n - len(slacks)
        self.slack_set = SlackSet(P, A, slacks, settings) if many and settings.slack_set else None

    def solve(self, P_vals, q, A_vals, l, u, x0=None, *, update_P=True, update_A=True) -> QpSolution:
        """As :meth:`_DenseQp.solve`; with a :class:`SlackSet`, its stages first, the whole
        QP only when they cannot answer."""
        if self.slack_set is None:
            return super().solve(P_vals, q, A_vals, l, u, x0, update_P=update_P, update_A=update_A)
        t0 = time.perf_counter()
        sol, iters = self.slack_set.solve(P_vals, q, A_vals, l, u, x0, update_P=update_P, update_A=update_A)
        if sol is not None:
            return sol
        left_s = _time_left_s(self._settings.time_limit_s, t0)  # the stages share the solve's time limit
        if left_s is not None and left_s <= 0:
            return QpSolution(None, TIME_LIMIT, "run time limit reached", iters, time.perf_counter() - t0, stage=3)
        whole = super().solve(P_vals, q, A_vals, l, u, x0, update_P=update_P, update_A=update_A, limit_s=left_s)
        self.slack_set.answered_whole(whole.x)
        return QpSolution(whole.x, whole.status_val, whole.status, whole.iterations + iters,
                          time.perf_counter() - t0, whole.primal_residual, stage=3)

    def _allocate(self, *, simple_bounds: bool) -> None:
        super()._allocate(simple_bounds=simple_bounds)
        self._sense = np.zeros(self.m, dtype=np.intc)
        self._eq = np.zeros(self.m, dtype=bool)
        self._eq_now = np.zeros(self.m, dtype=bool)
        self._lam: np.ndarray | None = None  # the last solve's multipliers (> 0 upper, < 0 lower bound active)

    @property
    def multipliers(self) -> np.ndarray | None:
        """The last solve's multipliers, simple bounds first then the general rows (> 0 where
        an upper bound holds, < 0 a lower one, OSQP's convention); None after a failed solve."""
        return self._lam

    def _status(self, flag: int) -> tuple[int, str]:
        return self._STATUS.get(int(flag), (SOLVER_ERROR, f"DAQP exit flag {int(flag)}"))

    def _run(self, new_P, new_A, x0, limit_s):
        np.equal(self._lo, self._hi, out=self._eq_now)
        self._eq_now &= np.abs(self._lo) < self.infinity
        new_sense = self._solver is None or not np.array_equal(self._eq_now, self._eq)
        warm = new_sense and self._solver is not None and self._lam is not None
        if new_sense:
            np.copyto(self._eq, self._eq_now)
            self._sense.fill(0)
            if warm:  # keep the working set: active (1), at its lower bound (2)
                self._sense[self._lam != 0] = 1
                self._sense[self._lam < 0] += 2
            self._sense[self._eq] = 5  # active + immutable: an equality
        out = self._solve_daqp(new_P, new_A, new_sense, x0, limit_s)
        if warm and out[1] not in (SOLVED, SOLVED_INACCURATE):  # refused that working set: from the equalities alone
            self._sense.fill(0)
            self._sense[self._eq] = 5
            again = self._solve_daqp(False, False, True, x0, limit_s)
            out = (*again[:4], out[4] + again[4])
        return out

    def _solve_daqp(self, new_P, new_A, new_sense, x0, limit_s: float | None = None):
        """One update and solve; ``limit_s``: this solve's time limit (s) instead of the setting's."""
        t0 = time.perf_counter()
        s = self._settings
        limits = {"iter_limit": int(s.max_iter), "time_limit": float(s.time_limit_s if limit_s is None else limit_s)}
        if self._solver is None:
            model = self._lib.Model()
            flag, _setup_s = model.setup(self._H, self._f, self._G, self._hi, self._lo, self._sense,
                                         primal_start=None if x0 is None else np.ascontiguousarray(x0, dtype=float))
            if flag < 0:
                return (None, *self._status(flag), 0, time.perf_counter() - t0)
            model.settings = limits
            self._limited = limit_s is not None
            self._solver = model
        else:
            if limit_s is not None or self._limited:  # this solve's own limit, or back to the setting's
                self._solver.settings = limits
                self._limited = limit_s is not None
            flag = self._solver.update(
                H=self._H if new_P else None,
                f=self._f,
                A=self._G if new_A else None,
                bupper=self._hi,
                blower=self._lo,
                sense=self._sense if new_sense else None,
            )
            if flag < 0:
                return (None, *self._status(flag), 0, time.perf_counter() - t0)
        x, _fval, flag, info = self._solver.solve()
        run_time = time.perf_counter() - t0  # update (the factorisations) and solve
        self._lam = info["lam"] if flag > 0 else None
        return (x, *self._status(flag), int(info["iterations"]), run_time)


class SlackSet:
    """A QP's exact-penalty slacks, solved as few at a time as the answer needs (DAQP).

    The controller's QP (agentd/control/mpc.py) carries slack columns s >= 0, each with a
    linear cost q_c > 0 and a small curvature eps, that let its safety rows give way when
    nothing else can (an exact L1 penalty). Most ticks need none of them, yet a dense
    solver pays for every one: DAQP's update of the constraint matrix costs O(m n^2), and
    the thesis's rows carry one slack each (n = 349 for 29 neighbours over 15 steps,
    against 30 inputs). So the QP is solved in stages, and a stage's answer is taken only
    when it meets the optimality (KKT) conditions of the whole QP:

    1. with no slack column (every row hard): a persistent, warm-started DAQP on the
       reduced problem;
    2. with the slack columns of a set S: those of rows the shifted plan x0 violates,
       those whose condition failed in stage 1 and those positive in the last answer; S
       grows by the columns whose condition fails, for at most :data:`SLACK_SET_ROUNDS`
       rounds, each a fresh DAQP on the n - |C| + |S| columns;
    3. else the whole QP (:class:`DaqpQp`'s own persistent solver), as without a slack set.

    Why an answer so checked is the whole QP's. A stage solves the whole QP with the
    slacks of C \\ S fixed at 0, exactly (an active-set method, to DAQP's 1e-6 primal
    tolerance), with multipliers y (y < 0 where a lower bound holds, as OSQP's). Its x
    then meets the whole QP's primal feasibility (s_c = 0 meets s_c's bound row, since
    l_c = 0 <= u_c, checked at every solve) and its stationarity in every variable but
    the left-out slacks. For a left-out s_c stationarity reads eps 0 + q_c + sum_r A[r, c]
    y_r + y_c = 0, y_c being the multiplier of s_c's own bound row, which must be <= 0
    (a lower bound, active): so the condition is the reduced cost q_c + sum_r A[r, c] y_r
    >= 0. With it every KKT condition of the whole QP holds; the whole QP is strictly
    convex (P positive definite on the other columns, eps > 0 on the slacks), so its
    optimum is unique and is this answer. Stage 2 adds columns only, so it ends within |C|
    rounds even without the round limit. The slack columns must be simple bounds (A's
    rows 0..n-1 the identity) and touch no other column in P; otherwise a ValueError.
    """

    def __init__(self, P: Pattern, A: Pattern, slacks: np.ndarray, settings: SolverSettings):
        n, m = A.shape[1], A.shape[0]
        C = np.unique(np.asarray(slacks, dtype=np.int64))
        if C.size == 0 or C[0] < 0 or C[-1] >= n:
            raise ValueError("slack columns must be columns of the QP")
        is_slack = np.zeros(n, bool)
        is_slack[C] = True
        K = np.flatnonzero(~is_slack)
        pr, pc = P.entries()
        if np.any((is_slack[pr] | is_slack[pc]) & (pr != pc)):
            raise ValueError("a slack column is coupled to another column in P")
        ar, ac = A.entries()
        if not _identity_block(ar, ac, n):
            raise ValueError("the slack set needs A's rows 0..n-1 to be simple bounds")
        self.n, self.C, self.K = n, C, K  #: columns; slack columns (|C|,), the others (|K|,)
        self._settings = settings
        self._daqp = importlib.import_module("daqp")  # stage 2's one-shot solves
        col_of = np.full(n, -1, np.int64)
        col_of[K] = np.arange(K.size)
        # stage 1: the columns K, the bound rows of K and every general row
        self._keep_P = ~(is_slack[pr] | is_slack[pc])
        self._keep_A = ~is_slack[ac] & ((ar >= n) | ~is_slack[np.minimum(ar, n - 1)])
        self._rows1 = np.r_[K, np.arange(n, m)]
        row_of = np.full(m, -1, np.int64)
        row_of[self._rows1] = np.arange(self._rows1.size)
        P1, A1 = Pattern(K.size, K.size), Pattern(self._rows1.size, K.size)
        P1.add(col_of[pr[self._keep_P]], col_of[pc[self._keep_P]])
        A1.add(row_of[ar[self._keep_A]], col_of[ac[self._keep_A]])
        self.hard = DaqpQp(P1, A1, settings)
        assert self.hard.simple_bounds  # (rows 0..|K|-1 of A1 are the identity on K)
        # the general rows' entries in slack columns: the reduced costs' sums
        e = np.flatnonzero((ar >= n) & is_slack[ac])
        self._B_e, self._B_row = e, ar[e] - n  # (general row index)
        slot_of = np.full(n, -1, np.int64)
        slot_of[C] = np.arange(C.size)
        self._B_slot = slot_of[ac[e]]
        self._rows_with = np.unique(self._B_row)  # general rows holding a slack
        # stage 2 works on dense copies of the whole QP
        self._lay = _DenseLayout(P, A, simple_bounds=True)
        self._H = np.zeros((n, n))
        self._G = np.zeros((m - n, n))
        self._last_positive = np.zeros(C.size, bool)
        self.stages = np.zeros(4, np.int64)  #: answers per stage (index 1..3)

    def answered_whole(self, x: np.ndarray | None) -> None:
        """Stage 3 (the whole QP) answered ``x`` (None: no answer): counted, and the slacks
        positive in it are where stage 2 starts next time."""
        self.stages[3] += 1
        if x is not None:
            self._last_positive = x[self.C] > 0

    def counts(self) -> dict[str, int]:
        """The solves each stage answered so far."""
        return {"no_slack": int(self.stages[1]), "some_slacks": int(self.stages[2]), "whole_qp": int(self.stages[3])}

    def _reduced_costs(self, q, A_vals, y_general: np.ndarray) -> np.ndarray:
        """q_c + sum_r A[r, c] y_r for every slack column c (y over the general rows)."""
        w = A_vals[self._B_e] * y_general[self._B_row]
        return q[self.C] + np.bincount(self._B_slot, weights=w, minlength=self.C.size)

    def _failing(self, q, A_vals, y_general, u, left_out: np.ndarray) -> np.ndarray:
        """The left-out slack columns (mask over C) whose reduced cost is negative."""
        g = self._reduced_costs(q, A_vals, y_general)
        tol = 1e-9 * (1.0 + np.abs(q[self.C]))
        return left_out & (g < -tol) & (u[self.C] > 0)

    def solve(self, P_vals, q, A_vals, l, u, x0, *, update_P: bool, update_A: bool) -> tuple[QpSolution | None, int]:
        """Stages 1 and 2: (the answer, its iterations) or (None, iterations spent) for stage 3."""
        t0 = time.perf_counter()
        n, C, K = self.n, self.C, self.K
        if np.any(l[C] != 0.0) or np.any(u[C] < 0.0):
            return None, 0
        sol = self.hard.solve(P_vals[self._keep_P], q[K], A_vals[self._keep_A], l[self._rows1], u[self._rows1],
                              None if x0 is None else x0[K], update_P=update_P, update_A=update_A)
        iters = sol.iterations
        left_out = np.ones(C.size, bool)
        S = self._last_positive & (u[C] > 0)
        if sol.x is not None and sol.status_val == SOLVED:
            bad = self._failing(q, A_vals, self.hard.multipliers[K.size :], u, left_out)
            if not bad.any():
                x = np.zeros(n)
                x[K] = sol.x
                self._last_positive[:] = False
                self.stages[1] += 1
                return QpSolution(x, SOLVED, "solved", iters, time.perf_counter() - t0, sol.primal_residual, stage=1), iters
            S |= bad
        # stage 2
        lay = self._lay
        np.put(self._H, lay.P_upper, P_vals)
        np.put(self._H, lay.P_lower, P_vals)
        np.put(self._G, lay.G_flat, A_vals[lay.gen_sel])
        lo_g, hi_g = l[n:], u[n:]
        if x0 is not None:  # rows the shifted plan violates with no slack
            r = self._rows_with
            act = self._G[np.ix_(r, K)] @ x0[K]
            viol = r[(act < lo_g[r] - 1e-9) | (act > hi_g[r] + 1e-9)]
            if viol.size:
                S[self._B_slot[np.isin(self._B_row, viol)]] = True
        S &= u[C] > 0
        if not S.any():  # stage 2 would be stage 1 again: nothing points at a slack
            return None, iters
        inf = DaqpQp.infinity
        eq_g = (lo_g == hi_g) & (np.abs(lo_g) < inf)
        s = self._settings
        for _ in range(SLACK_SET_ROUNDS):
            left_s = _time_left_s(s.time_limit_s, t0)
            if left_s is not None and left_s <= 0:
                return None, iters
            J = np.r_[K, C[S]]
            H = self._H[np.ix_(J, J)]
            G = self._G[:, J]
            lo = np.clip(np.r_[l[J], lo_g], -inf, inf)
            hi = np.clip(np.r_[u[J], hi_g], -inf, inf)
            sense = np.zeros(lo.size, dtype=np.intc)
            sense[J.size :][eq_g] = 5
            sense[: J.size][(l[J] == u[J])] = 5
            xs, _f, flag, info = self._daqp.solve(H, q[J], G, hi, lo, sense, iter_limit=int(s.max_iter),
                                                  time_limit=0.0 if left_s is None else float(left_s))  # (0: none)
            iters += int(info["iterations"])
            if flag != 1:
                return None, iters
            left_out = ~S
            bad = self._failing(q, A_vals, info["lam"][J.size :], u, left_out)
            if not bad.any():
                x = np.zeros(n)
                x[J] = xs
                pri = _violation((xs, l[J], u[J]), (G @ xs, lo_g, hi_g))
                self._last_positive = x[C] > 0
                self.stages[2] += 1
                sol = QpSolution(x, SOLVED, "solved", iters, time.perf_counter() - t0, pri, stage=2)
                return (sol if usable(SOLVED, pri, s) else None), iters
            S |= bad
        return None, iters


class ProxsuiteQp(_DenseQp):
    """ProxQP (proxsuite), a proximal augmented-Lagrangian method, dense backend with its
    box constraints for the simple bounds.

    Infinite bounds are given as they are (ProxQP takes +-inf), rows with l == u as two-sided
    rows. ``eps_abs``, ``eps_rel`` and ``max_iter`` (outer iterations) are ProxQP's own
    settings of the same name; it has no time limit. Warm start: from ``x0`` when given,
    else from the previous result."""

    backend = module = "proxsuite"

    def _run(self, new_P, new_A, x0, limit_s):  # (no time limit: limit_s unused)
        px = self._lib.proxqp
        lay, n = self._lay, self.n
        lo_g, hi_g = self._lo[lay.r0 :], self._hi[lay.r0 :]
        box = (self._lo[:n], self._hi[:n]) if lay.box else ()
        if self._solver is None:
            self._solved = False
            qp = px.dense.QP(n, 0, lay.mg, lay.box)
            st, s = qp.settings, self._settings
            st.eps_abs, st.eps_rel, st.max_iter = float(s.eps_abs), float(s.eps_rel), int(s.max_iter)
            st.verbose = False
            st.compute_timings = True
            qp.init(self._H, self._f, None, None, self._G, lo_g, hi_g, *box)
            self._solver = qp
            self._status_map = {
                px.QPSolverOutput.PROXQP_SOLVED: (SOLVED, "solved"),
                px.QPSolverOutput.PROXQP_MAX_ITER_REACHED: (MAX_ITER, "maximum iterations reached"),
                px.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE: (PRIMAL_INFEASIBLE, "primal infeasible"),
                px.QPSolverOutput.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: (PRIMAL_INFEASIBLE_INACCURATE, "solved the closest primal feasible problem"),
                px.QPSolverOutput.PROXQP_DUAL_INFEASIBLE: (DUAL_INFEASIBLE, "dual infeasible"),
                px.QPSolverOutput.PROXQP_NOT_RUN: (UNSOLVED, "not run"),
            }
        else:
            self._solver.update(self._H if new_P else None, self._f, None, None, self._G if new_A else None, lo_g, hi_g, *box)
        qp = self._solver
        if x0 is not None:
            qp.settings.initial_guess = px.InitialGuess.WARM_START
            qp.solve(np.ascontiguousarray(x0, dtype=float), None, None)
        else:  # (with no previous result ProxQP 0.8 crashes on WARM_START_WITH_PREVIOUS_RESULT)
            qp.settings.initial_guess = (px.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT if self._solved
                                         else px.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS)
            qp.solve()
        self._solved = True
        info = qp.results.info
        status_val, status = self._status_map.get(info.status, (SOLVER_ERROR, str(info.status)))
        return np.array(qp.results.x), status_val, status, int(info.iter), float(info.run_time) * 1e-6


class PiqpQp(_DenseQp):
    """PIQP, a proximal interior-point method, dense backend (it reads the upper triangle
    of P) with its box constraints for the simple bounds.

    Infinite bounds are given as they are. A general row with both bounds infinite is
    handed over as the row 0 <= 1 (its coefficients zeroed here): PIQP would zero such a
    row itself, print a warning, and keep it zeroed once the row is in force again. Rows
    with l == u are two-sided rows. ``eps_abs``, ``eps_rel`` (also on the duality gap) and
    ``max_iter`` are PIQP's settings; it has no time limit. An interior-point method
    starts from its own central point: ``x0`` is not used."""

    backend = module = "piqp"
    symmetric = False
    order = "F"

    _STATUS_NAMES = {
        "PIQP_SOLVED": (SOLVED, "solved"),
        "PIQP_MAX_ITER_REACHED": (MAX_ITER, "maximum iterations reached"),
        "PIQP_PRIMAL_INFEASIBLE": (PRIMAL_INFEASIBLE, "primal infeasible"),
        "PIQP_DUAL_INFEASIBLE": (DUAL_INFEASIBLE, "dual infeasible"),
        "PIQP_NUMERICS": (NUMERICAL_ERROR, "numerical error"),
        "PIQP_UNSOLVED": (UNSOLVED, "unsolved"),
        "PIQP_INVALID_SETTINGS": (SOLVER_ERROR, "invalid settings"),
    }

    def _allocate(self, *, simple_bounds: bool) -> None:
        super()._allocate(simple_bounds=simple_bounds)
        self._off = np.zeros(self._lay.mg, dtype=bool)  # general rows given as 0 <= 1
        self._off_now = np.zeros(self._lay.mg, dtype=bool)
        self._status_map = {getattr(self._lib.Status, k): v for k, v in self._STATUS_NAMES.items()}

    def _run(self, new_P, new_A, x0, limit_s):  # (no time limit: limit_s unused)
        lay, n = self._lay, self.n
        lo_g, hi_g = self._lo[lay.r0 :], self._hi[lay.r0 :]
        np.logical_and(np.isinf(lo_g), np.isinf(hi_g), out=self._off_now)
        if new_A or not np.array_equal(self._off_now, self._off):
            if not new_A:  # rows back in force: their coefficients again
                np.put(self._G, lay.G_flat, self._A_last[lay.gen_sel])
            np.copyto(self._off, self._off_now)
            self._G[self._off] = 0.0
            new_A = True
        hi_g[self._off] = 1.0
        G = self._G if lay.mg else None
        rows = (lo_g, hi_g) if lay.mg else (None, None)
        box = (self._lo[:n], self._hi[:n]) if lay.box else (None, None)
        if self._solver is None:
            solver = self._lib.DenseSolver()
            st, s = solver.settings, self._settings
            st.eps_abs, st.eps_rel, st.max_iter = float(s.eps_abs), float(s.eps_rel), int(s.max_iter)
            st.eps_duality_gap_abs, st.eps_duality_gap_rel = float(s.eps_abs), float(s.eps_rel)
            st.verbose = False
            st.compute_timings = True
            solver.setup(self._H, self._f, None, None, G, *rows, *box)
            self._solver = solver
        else:
            self._solver.update(P=self._H if new_P else None, c=self._f, G=G if new_A else None,
                                h_l=rows[0], h_u=rows[1], x_l=box[0], x_u=box[1])
        status = self._solver.solve()
        r = self._solver.result
        status_val, text = self._status_map.get(status, (SOLVER_ERROR, str(status)))
        return np.array(r.x), status_val, text, int(r.info.iter), float(r.info.run_time)


# --------------------------------------------------------------------------- choosing one

#: every backend by name, with the module it needs and its class
BACKENDS: dict[str, tuple[str, type]] = {
    name: (BACKEND_MODULES[name], cls)
    for name, cls in (("osqp", OsqpQp), ("daqp", DaqpQp), ("proxsuite", ProxsuiteQp), ("piqp", PiqpQp))
}


def make_qp(P: Pattern, A: Pattern, settings: SolverSettings, slacks: np.ndarray | None = None):
    """The solver ``settings.backend`` names, for the patterns P (upper triangle) and A.
    ``slacks``: the exact-penalty slack columns, which DAQP solves as a :class:`SlackSet`
    (when ``settings.slack_set``); the other backends take the whole QP."""
    name = settings.backend
    if name not in BACKENDS:
        raise ValueError(f"unknown QP backend {name!r}; known: {', '.join(BACKENDS)}")
    if name not in installed_backends():
        raise ValueError(f"QP backend {name!r} is not installed (pip install {BACKENDS[name][0]}); installed: {', '.join(installed_backends())}")
    if name == "daqp":
        return DaqpQp(P, A, settings, slacks)
    return BACKENDS[name][1](P, A, settings)
