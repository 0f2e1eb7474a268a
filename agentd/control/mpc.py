"""One agent's MPC: cost variants, safety rows and the OSQP problem, tick by tick.

Decision vector x = [vec(U); s]: U (Hu, 3) the inputs u(k|k) ... u(k+Hu-1|k) flattened
step-major (index 3*step + axis), s >= 0 one slack per safety row (workspace: one per
predicted step) carrying an exact L1 penalty, so the QP is feasible whatever the state.

Cost (thesis's factor-2 convention, Phi = 1/2 U'HU + f'U):
  tracking error e = alpha M U + c, with c (Hp, 3) and alpha set by the reference:
    predefined path (4.3):          c_t = z_i - r_i(k+t),                  alpha = 1
    local consensus, decentralised: c_t = z_i - q_i(k) (4.21),             alpha = 1
    local consensus, distributed:   c_t = z_i - A_i,t (4.25), B_i = P_U/(N+1), alpha = N/(N+1)
  H_U = 2 (alpha^2 M'WM + gamma I) per axis, f = 2 alpha M'W c; W = beta on rows Hw..Hp.
Soft penalties add their gradient at the linearisation point U0 to f and, optionally,
the PSD rank-one part of their Hessian to H (math-notes: the -k P_U'P_U part is
negative definite and is never added).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from .consensus import ConsensusPath
from .errors import InvalidSettings, InvalidState
from .prediction import hold_plan, input_to_position, rollout_plan
from .penalties import avoidance_penalty, connectivity_penalty
from .qp import OsqpQp, Pattern
from .settings import MpcSettings
from .types import ControlResult, NeighborInfo, SolveStatus

_XY = slice(0, 2)
SLACK_QUADRATIC = 1.0  #: curvature on each slack (normalised cost units), see _build_pattern
QUAD_CAP = 100.0  #: largest rank-one penalty curvature, in units of the tracking Hessian's mean diagonal


def _finite_vec(v, shape: tuple[int, ...], who: str, field: str) -> np.ndarray:
    """``v`` as a float array of ``shape``; the error names ``who`` and ``field`` (built only on failure)."""
    a = np.asarray(v, dtype=float)
    if a.shape != shape:
        raise InvalidState(f"{who} {field} must have shape {shape}; got {a.shape}")
    if not math.isfinite(a.sum()):  # NaN and inf propagate through the sum
        raise InvalidState(f"{who} {field} must be finite; got {a.tolist()}")
    return a


class _Neighbor(NamedTuple):
    """A validated :class:`NeighborInfo` (cheaper to build on the hot path than the dataclass)."""

    id: str
    position_m: np.ndarray  # (3,)
    offset_m: np.ndarray  # (3,)
    plan_u_m_s: np.ndarray | None  # (L, 3)
    age_ticks: int
    consensus: bool
    clearance_m: float


class AgentController:
    """The MPC of agent ``agent_id``; build once, call :meth:`step` every tick.

    ``max_neighbors`` bounds how many other agents can enter one problem (the sparsity
    pattern is sized for it). ``path`` is required for the predefined-path reference and
    ``agent_index`` is this agent's row in it.
    """

    def __init__(
        self,
        settings: MpcSettings,
        agent_id: str,
        offset_m: Sequence[float],
        max_neighbors: int,
        *,
        path: ConsensusPath | None = None,
        agent_index: int = 0,
    ):
        self.settings = settings
        self.id = agent_id
        self.offset_m = _finite_vec(offset_m, (3,), f"agent {agent_id}", "offset_m")
        c = settings.controller
        if c.reference == "predefined_path" and path is None:
            raise InvalidSettings("controller.reference", "predefined_path needs the mission's consensus path")
        self.path, self.agent_index = path, agent_index
        self.T, self.Hp, self.Hu = c.T, c.Hp, c.Hu
        self.M = input_to_position(c.T, c.Hp, c.Hu)  # (Hp, Hu)
        self._Mt = np.ascontiguousarray(self.M.T)  # (Hu, Hp)
        self.window = np.zeros(c.Hp)
        self.window[c.Hw - 1 :] = 1.0
        self.max_neighbors = max(0, int(max_neighbors))
        self.obstacles = settings.obstacles
        # the soft repulsion from a target we close on, turned counter-clockwise by swirl_deg:
        # everyone passes on the right
        th = math.radians(settings.avoidance.swirl_deg)
        self._swirl = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        # how far this agent can fly horizontally within the horizon, at its largest speed
        self._reach_m = float(np.hypot(*np.maximum(np.abs(c.u_min), np.abs(c.u_max))[:2])) * c.T * c.Hp
        self._u_min = np.tile(np.asarray(c.u_min, float), c.Hu)
        self._u_max = np.tile(np.asarray(c.u_max, float), c.Hu)
        self._prev_plan = np.zeros((c.Hu, 3))
        self._build_pattern()

    # ------------------------------------------------------------------ layout
    def _build_pattern(self) -> None:
        s, Hp, Hu = self.settings, self.Hp, self.Hu
        nU = 3 * Hu
        av, cn, ws = s.avoidance, s.connectivity, s.workspace
        self._n_targets = self.max_neighbors + len(self.obstacles)
        if av.hard_form == "per_step":
            n = Hp if av.hard_steps == 0 else min(av.hard_steps, Hp)
            # geometrically spaced steps, always including the first and the last
            self._av_steps = np.unique(np.round(np.geomspace(1, Hp, n)).astype(int) - 1)
        else:
            self._av_steps = np.arange(Hp)
        self._av_per = len(self._av_steps) if av.hard_form == "per_step" else 1
        self._n_av = self._n_targets * self._av_per if av.hard else 0
        self._n_cn = self.max_neighbors if cn.hard else 0
        # workspace rows: (step t, axis a, side +-1) for finite bounds
        ws_rows = []
        if ws.bounded:
            for t in range(Hp):
                for a in range(3):
                    if math.isfinite(ws.min_m[a]):
                        ws_rows.append((t, a, -1))
                    if math.isfinite(ws.max_m[a]):
                        ws_rows.append((t, a, +1))
        self._ws_rows = ws_rows
        self._n_ws_slack = Hp if ws_rows else 0
        n_slack = self._n_ws_slack + self._n_av + self._n_cn
        self.nU, self.n_slack = nU, n_slack
        n = nU + n_slack
        # slack column offsets
        self._col_ws = nU
        self._col_av = nU + self._n_ws_slack
        self._col_cn = self._col_av + self._n_av

        # ---- P: the U block, dense upper triangle when x-y coupling can appear
        P = Pattern(n, n)
        iu, ju = np.triu_indices(nU)
        dense = av.quadratic or (cn.soft and cn.quadratic)
        if not dense:
            keep = (iu % 3) == (ju % 3)
            iu, ju = iu[keep], ju[keep]
        self._P_slice = P.add(iu, ju)
        self._P_idx = (iu, ju)
        self._P_si, self._P_sj, self._P_same = iu // 3, ju // 3, ((iu % 3) == (ju % 3)).astype(float)
        # a small quadratic on every slack: the exact L1 penalty stays in charge, and ADMM
        # converges far better than on the bare linear (LP-like) slack cost
        self._P_slack = P.add(nU + np.arange(n_slack), nU + np.arange(n_slack))
        self._P_pattern = P

        # ---- A
        m = nU + n_slack + len(ws_rows) + self._n_av + self._n_cn
        A = Pattern(m, n)
        r = 0
        self._A_box = A.add(np.arange(nU), np.arange(nU))
        r += nU
        self._A_slack = A.add(r + np.arange(n_slack), nU + np.arange(n_slack))
        r += n_slack
        self._row_ws = r
        ws_r, ws_c = [], []
        for k, (t, a, _side) in enumerate(ws_rows):
            ws_r += [r + k] * (Hu + 1)
            ws_c += [3 * sidx + a for sidx in range(Hu)] + [self._col_ws + t]
        self._A_ws = A.add(np.array(ws_r, np.int64), np.array(ws_c, np.int64))
        r += len(ws_rows)
        self._row_av = r
        xy_cols = np.array([3 * sidx + a for sidx in range(Hu) for a in (0, 1)])
        av_r = np.repeat(r + np.arange(self._n_av), 2 * Hu + 1)
        av_c = np.concatenate([np.r_[xy_cols, self._col_av + k] for k in range(self._n_av)]) if self._n_av else np.zeros(0, np.int64)
        self._A_av = A.add(av_r, av_c)
        r += self._n_av
        self._row_cn = r
        cn_r = np.repeat(r + np.arange(self._n_cn), 3 * Hu + 1)
        cn_c = np.concatenate([np.r_[np.arange(nU), self._col_cn + k] for k in range(self._n_cn)]) if self._n_cn else np.zeros(0, np.int64)
        self._A_cn = A.add(cn_r, cn_c)
        r += self._n_cn
        self._A_pattern = A
        self.m = m

        # constant values
        Av = np.zeros(A.nnz)
        Av[self._A_box] = 1.0
        Av[self._A_slack] = 1.0
        ws_vals = []
        self._ws_scale = np.array([1.0 / np.linalg.norm(self.M[t]) for t, _a, _s in ws_rows])
        for (t, _a, side), sc in zip(ws_rows, self._ws_scale):
            ws_vals += list(self.M[t] * sc) + [1.0 if side < 0 else -1.0]
        Av[self._A_ws] = ws_vals
        self._A_vals = Av
        self._P_vals = np.zeros(P.nnz)
        self._P_vals[self._P_slack] = SLACK_QUADRATIC
        self._l = np.full(m, -np.inf)
        self._u = np.full(m, np.inf)
        self._l[:nU], self._u[:nU] = self._u_min, self._u_max
        self._l[nU : nU + n_slack] = 0.0
        self._q = np.zeros(n)
        self._q[nU:] = self.settings.controller.solver.slack_weight
        self._qp = OsqpQp(P, A, self.settings.controller.solver)
        self._scale = 1.0

    # ------------------------------------------------------------------ public
    def reset(self) -> None:
        """Forget the previous plan (after a fallback, a restart or a formation change)."""
        self._prev_plan = np.zeros((self.Hu, 3))

    def qp_matrices(self) -> dict[str, np.ndarray]:
        """The last QP as dense arrays, for inspection and tests.

        ``H`` (3Hu, 3Hu) and ``f`` (3Hu,) are the cost of U in the thesis's convention
        (unnormalised); ``P``, ``q``, ``A``, ``l``, ``u`` are what OSQP was given (the
        objective scaled by ``scale``), over x = [vec(U); slacks].
        """
        P_upper = self._P_pattern.matrix(self._P_vals).toarray()
        P = P_upper + np.triu(P_upper, 1).T
        nU = self.nU
        return {
            "H": P[:nU, :nU] / self._scale,
            "f": self._q[:nU] / self._scale,
            "P": P,
            "q": self._q.copy(),
            "A": self._A_pattern.matrix(self._A_vals).toarray(),
            "l": self._l.copy(),
            "u": self._u.copy(),
            "scale": np.array(self._scale),
        }

    def set_offset(self, offset_m: Sequence[float]) -> None:
        self.offset_m = _finite_vec(offset_m, (3,), f"agent {self.id}", "offset_m")

    def step(self, k: int, position_m: Sequence[float], neighbors: Sequence[NeighborInfo]) -> ControlResult:
        """One control tick: build the QP for x_i(k) and the neighbours, solve, return u(k|k)."""
        t0 = time.perf_counter()
        x = _finite_vec(position_m, (3,), f"agent {self.id}", "position_m")
        nbrs = [self._check_neighbor(nb) for nb in neighbors]
        s, c = self.settings, self.settings.controller
        Hp, Hu, M = self.Hp, self.Hu, self.M
        z = x - self.offset_m

        # ---- neighbour predictions: (Hp+1, 3) rows k..k+Hp
        distributed = c.architecture == "distributed"
        futures = self._neighbor_futures(nbrs, distributed)
        cons = [i for i, nb in enumerate(nbrs) if nb.consensus]

        # ---- tracking reference
        if c.reference == "predefined_path":
            ref = self.path.window(self.agent_index, k, Hp)  # (Hp, 3)
            cvec = z[None, :] - ref
            alpha = 1.0
            err = float(np.linalg.norm(z - self.path.at(k)[self.agent_index]))
        else:
            zs_now = [futures[i][0] - nbrs[i].offset_m for i in cons]
            q_now = (z + sum(zs_now, np.zeros(3))) / (len(cons) + 1)
            err = float(np.linalg.norm(z - q_now))
            if distributed and cons:
                zsum = sum((futures[i][1:] - nbrs[i].offset_m for i in cons), np.zeros((Hp, 3)))
                A_i = (zsum + z[None, :]) / (len(cons) + 1)
                cvec = z[None, :] - A_i
                alpha = len(cons) / (len(cons) + 1)
            else:
                cvec = np.repeat((z - q_now)[None, :], Hp, axis=0)
                alpha = 0.0 if (distributed and not cons) else 1.0
        beta = c.adaptive_beta.beta(err) if c.adaptive_beta.enabled else c.beta
        w = beta * self.window  # (Hp,)
        MtW = M.T * w[None, :]  # (Hu, Hp)
        H_axis = 2.0 * (alpha * alpha * (MtW @ M) + c.gamma * np.eye(Hu))  # (Hu, Hu)
        f = 2.0 * alpha * (MtW @ cvec)  # (Hu, 3)

        # ---- linearisation point
        shifted = hold_plan(self._prev_plan, Hu, 1)  # (Hu, 3): warm start, and U0 when linearising there
        U0 = shifted if s.avoidance.linearization == "shifted_plan" else np.zeros((Hu, 3))
        own = x[None, :] + M @ U0  # (Hp, 3) predicted own positions at U0

        # ---- avoidance targets: neighbours (all heard, or graph neighbours) and obstacles
        av = s.avoidance
        avoid_idx = [i for i, nb in enumerate(nbrs) if av.avoid == "heard" or nb.consensus]
        dropped = 0
        if len(avoid_idx) > self.max_neighbors:
            dist = [np.linalg.norm(futures[i][0, :2] - x[:2]) for i in avoid_idx]
            order = np.argsort(dist)
            dropped = len(avoid_idx) - self.max_neighbors
            avoid_idx = [avoid_idx[j] for j in order[: self.max_neighbors]]
        quad_terms: list[tuple[float, np.ndarray]] = []  # (coef, g (Hu, 3)) -> coef * g g'
        if av.mode != "none":
            targets = [futures[i][1:, :2] for i in avoid_idx]
            safe = [av.D + av.margin + nbrs[i].clearance_m for i in avoid_idx]
            slot = list(range(len(avoid_idx)))
            for o_i, ob in enumerate(self.obstacles):
                targets.append(np.repeat(np.asarray(ob.center_xy_m, float)[None, :], Hp, axis=0))
                safe.append(av.D + av.margin + ob.radius_m)
                slot.append(self.max_neighbors + o_i)
            if targets:
                Ot = np.stack(targets)  # (J, Hp, 2)
                Ds = np.asarray(safe)  # (J,)
                a = own[None, :, _XY] - Ot  # (J, Hp, 2)
                h2 = (a * a).sum(axis=(1, 2)) / Hp
                Mta = self._Mt @ a  # (J, Hu, 2): M' a per target
                if av.soft and av.k_d > 0:
                    pen = avoidance_penalty(M, a, Ds, av.k_d, av.gain_eps, av.gain_cap, Mta)
                    if av.swirl_deg and err > av.D:
                        # while still far from its reference (err > D), turn the repulsion of the
                        # targets within reach; a formation that is reached is left untouched
                        turn = np.linalg.norm(x[None, :2] - Ot[:, 0], axis=1) < Ds + 2.0 * self._reach_m
                        g_j = -pen.gain[:, None, None] * pen.Mta  # (J, Hu, 2) per-target gradients
                        f[:, _XY] += g_j[~turn].sum(axis=0) + g_j[turn].sum(axis=0) @ self._swirl.T
                    else:
                        f[:, _XY] += pen.grad
                    if av.quadratic:
                        for j in range(len(targets)):
                            g = np.zeros((Hu, 3))
                            g[:, _XY] = pen.Mta[j]
                            quad_terms.append((float(pen.rank_one[j]), g))
                if av.hard:
                    # Rows only for targets that can come within D during the horizon: beyond
                    # reach (both at full speed, towards each other) a row can never bind.
                    reach = Ds + self._reach_m + np.where(np.asarray(slot) < self.max_neighbors, self._reach_m, 0.0)
                    near = np.linalg.norm(x[None, :2] - Ot[:, 0], axis=1) < reach
                    idx = np.flatnonzero(near)
                    self._fill_avoidance_rows(a[idx], Mta[idx], h2[idx], Ds[idx], own, Ot[idx], U0, [slot[j] for j in idx])
            elif self._n_av:
                self._clear_rows(self._row_av, self._n_av)

        # ---- connectivity with graph neighbours (3D)
        cn = s.connectivity
        if cn.mode != "none":
            cn_idx = cons[: self.max_neighbors]
            if cn_idx:
                Xj = np.stack([futures[i][1:] for i in cn_idx])  # (J, Hp, 3)
                a = own[None] - Xj
                h2 = (a * a).sum(axis=(1, 2)) / Hp
                Mta = self._Mt @ a  # (J, Hu, 3)
                if cn.soft and cn.k_c > 0:
                    pen = connectivity_penalty(M, a, cn.E, cn.k_c, cn.gain_eps, cn.gain_cap, Mta)
                    f += pen.grad
                    for j in range(len(cn_idx) if cn.quadratic else 0):
                        if pen.rank_one[j] > 0:
                            quad_terms.append((float(pen.rank_one[j]), pen.Mta[j]))
                if cn.hard:
                    self._fill_connectivity_rows(Mta, h2, U0)
            elif cn.hard:
                self._clear_rows(self._row_cn, self._n_cn)

        # ---- workspace bounds (rows constant, bounds move with x)
        if self._ws_rows:
            ws = s.workspace
            base = x[None, :]
            for kk, (t, axis, side) in enumerate(self._ws_rows):
                r = self._row_ws + kk
                if side < 0:
                    self._l[r] = (ws.min_m[axis] - base[0, axis]) * self._ws_scale[kk]
                else:
                    self._u[r] = (ws.max_m[axis] - base[0, axis]) * self._ws_scale[kk]

        # ---- P values
        iu, ju = self._P_idx
        if quad_terms:
            H = np.kron(H_axis, np.eye(3))
            # Each rank-one term is capped at QUAD_CAP times the tracking Hessian's mean
            # diagonal: near D or E its coefficient diverges and would wreck OSQP's conditioning.
            limit = QUAD_CAP * float(np.trace(H_axis)) / Hu
            for coef, g in quad_terms:
                gv = g.ravel()
                g2 = float(gv @ gv)
                if g2 > 0:
                    H += min(coef, limit / g2) * np.outer(gv, gv)
            P_vals = H[iu, ju]
        else:
            P_vals = H_axis[self._P_si, self._P_sj] * self._P_same
        # Normalise the objective so its Hessian has unit mean diagonal: OSQP converges
        # better, and the slack weight is then relative to the cost's own scale.
        scale = Hu / max(float(np.trace(H_axis)), 1e-12)
        self._scale = scale
        P_all = np.empty(self._P_pattern.nnz)
        P_all[self._P_slice] = P_vals * scale
        P_all[self._P_slack] = SLACK_QUADRATIC
        update_P = self._store_P_vals(P_all)
        self._q[: self.nU] = f.ravel() * scale

        x0 = np.concatenate([shifted.ravel(), np.zeros(self.n_slack)])
        sol = self._qp.solve(self._P_vals, self._q, self._A_vals, self._l, self._u, x0, update_P=update_P)
        return self._finish(sol, x, t0, beta, err, len(nbrs), dropped)

    # ------------------------------------------------------------------ rows
    def _fill_avoidance_rows(self, a, Mta, h2, Ds, own, Ot, U0, slot) -> None:
        """Linearised hard avoidance rows for every target at once, written in place.

        a (J, Hp, 2) = own predicted positions at U0 minus target positions; Mta (J, Hu, 2)
        = M'a; h2 (J,) mean squared distance; Ds (J,) safety distance per target.
        squared: h^2(U0) + grad h^2 (U - U0) >= D^2 (thesis 4.10 / 4.31; per step: 4.4 / 4.28)
        tangent: n_t'(p_t(U) - o_t) >= D with n_t = a_t / ||a_t|| (math-notes), averaged or per step.
        """
        av, Hp, Hu, M = self.settings.avoidance, self.Hp, self.Hu, self.M
        per, steps = self._av_per, self._av_steps
        U0xy = U0[:, _XY]
        if av.hard_shape == "squared":
            if per == 1 and av.hard_form == "average":
                G = ((2.0 / Hp) * Mta)[:, None]  # (J, 1, Hu, 2)
                lo = (Ds**2 - h2 + (G[:, 0] * U0xy).sum(axis=(1, 2)))[:, None]
            else:
                a_s = a[:, steps]  # (J, S, 2)
                G = 2.0 * M[steps][None, :, :, None] * a_s[:, :, None, :]  # (J, S, Hu, 2)
                lo = Ds[:, None] ** 2 - (a_s * a_s).sum(axis=2) + (G * U0xy).sum(axis=(2, 3))
        else:
            norm = np.linalg.norm(a, axis=2, keepdims=True)
            nvec = np.where(norm > 1e-9, a / np.maximum(norm, 1e-9), np.array([1.0, 0.0]))  # (J, Hp, 2)
            G_all = M[None, :, :, None] * nvec[:, :, None, :]  # (J, Hp, Hu, 2)
            base = (nvec * (own[None, :, _XY] - Ot)).sum(axis=2) - (G_all * U0xy).sum(axis=(2, 3))
            if per == 1 and av.hard_form == "average":
                G = G_all.mean(axis=1, keepdims=True)
                lo = Ds[:, None] - base.mean(axis=1, keepdims=True)
            else:
                G = G_all[:, steps]
                lo = Ds[:, None] - base[:, steps]
        G = G.reshape(G.shape[0], per, 2 * Hu)
        # Scale every row to a unit-norm gradient: the constraint is unchanged, and its
        # slack (and so the exact penalty's weight) is in comparable units on every row.
        norms = np.linalg.norm(G, axis=2)
        inv = np.where(norms > 1e-12, 1.0 / np.maximum(norms, 1e-12), 1.0)
        vals = self._A_vals[self._A_av].reshape(self._n_targets, per, 2 * Hu + 1)  # a view: written in place
        vals[:, :, : 2 * Hu] = 0.0
        vals[:, :, 2 * Hu] = 1.0
        lo_all = np.full((self._n_targets, per), -np.inf)
        idx = np.asarray(slot, dtype=np.int64)
        vals[idx, :, : 2 * Hu] = G * inv[:, :, None]
        lo_all[idx] = lo * inv
        lo = lo_all.ravel()
        r0 = self._row_av
        self._l[r0 : r0 + self._n_av] = lo
        self._u[r0 : r0 + self._n_av] = np.inf

    def _fill_connectivity_rows(self, Mta, h2, U0) -> None:
        """Linearised hard connectivity rows: (2/Hp) a'M U - s <= E^2 - h^2 + (2/Hp) a'M U0."""
        E, Hp, Hu = self.settings.connectivity.E, self.Hp, self.Hu
        vals = self._A_vals[self._A_cn].reshape(self._n_cn, 3 * Hu + 1)  # a view: written in place
        vals[:, : 3 * Hu] = 0.0
        vals[:, 3 * Hu] = -1.0
        hi = np.full(self._n_cn, np.inf)
        for j in range(Mta.shape[0]):
            G = (2.0 / Hp) * Mta[j]
            vals[j, : 3 * Hu] = G.ravel()
            hi[j] = E * E - h2[j] + np.sum(G * U0)
        norms = np.linalg.norm(vals[:, : 3 * Hu], axis=1)
        inv = np.where(norms > 1e-12, 1.0 / np.maximum(norms, 1e-12), 1.0)
        vals[:, : 3 * Hu] *= inv[:, None]
        hi = hi * inv
        r0 = self._row_cn
        self._u[r0 : r0 + self._n_cn] = hi
        self._l[r0 : r0 + self._n_cn] = -np.inf

    def _clear_rows(self, row0: int, n: int) -> None:
        self._l[row0 : row0 + n] = -np.inf
        self._u[row0 : row0 + n] = np.inf

    def _store_P_vals(self, P_vals: np.ndarray) -> bool:
        """Keep P's new values; True when OSQP must be given them (changed, or not set up yet)."""
        if self._qp.is_set_up and np.array_equal(P_vals, self._P_vals):
            return False
        self._P_vals = P_vals
        return True

    def _neighbor_futures(self, nbrs: list[_Neighbor], distributed: bool) -> list[np.ndarray]:
        """Each neighbour's positions at k, ..., k+Hp: (Hp+1, 3) per neighbour.

        Distributed: rolled out from its plan (the whole shifted plan, or its first input
        held); otherwise, or without a plan, static at its last reported position. Plans of
        one length and age (the usual case) are rolled out together, exactly as
        :func:`rollout_plan` does one at a time.
        """
        Hp, T = self.Hp, self.T
        constant = self.settings.controller.neighbor_prediction == "constant_input"
        out: list[np.ndarray | None] = [None] * len(nbrs)
        groups: dict[tuple[int, int], list[int]] = {}
        for i, nb in enumerate(nbrs):
            if distributed and nb.plan_u_m_s is not None:
                L = 1 if constant else nb.plan_u_m_s.shape[0]
                groups.setdefault((L, nb.age_ticks), []).append(i)
            else:
                out[i] = np.repeat(nb.position_m[None, :], Hp + 1, axis=0)
        for (L, age), members in groups.items():
            if len(members) == 1:
                nb = nbrs[members[0]]
                out[members[0]] = rollout_plan(nb.position_m, nb.plan_u_m_s[:L], T, age, Hp)
                continue
            plans = np.stack([nbrs[i].plan_u_m_s[:L] for i in members])  # (G, L, 3)
            steps = plans[:, np.minimum(np.arange(age + Hp), L - 1)]  # inputs at k-age .. k+Hp-1
            start = np.stack([nbrs[i].position_m for i in members])[:, None, :]  # (G, 1, 3)
            zero = np.zeros((len(members), 1, 3))
            paths = start + T * np.concatenate([zero, np.cumsum(steps, axis=1)], axis=1)
            for g, i in enumerate(members):
                out[i] = paths[g, age:]
        return out  # type: ignore[return-value]

    # ------------------------------------------------------------------ checks
    def _check_neighbor(self, nb: NeighborInfo) -> _Neighbor:
        pos = _finite_vec(nb.position_m, (3,), f"neighbour {nb.id}", "position_m")
        off = _finite_vec(nb.offset_m, (3,), f"neighbour {nb.id}", "offset_m")
        plan = None
        if nb.plan_u_m_s is not None:
            plan = np.asarray(nb.plan_u_m_s, dtype=float)
            if plan.ndim != 2 or plan.shape[1] != 3 or plan.shape[0] < 1:
                raise InvalidState(f"neighbour {nb.id} plan_u_m_s must have shape (L, 3); got {plan.shape}")
            if not math.isfinite(plan.sum()):
                raise InvalidState(f"neighbour {nb.id} plan_u_m_s must be finite")
        age = int(nb.age_ticks)
        if age < 0:
            raise InvalidState(f"neighbour {nb.id} age_ticks must be >= 0; got {age}")
        clear = float(nb.clearance_m)
        if not (math.isfinite(clear) and clear >= 0.0):
            raise InvalidState(f"neighbour {nb.id} clearance_m must be finite and >= 0; got {nb.clearance_m}")
        return _Neighbor(nb.id, pos, off, plan, age, bool(nb.consensus), clear)

    def _finish(self, sol, x, t0, beta, err, n_nbrs, dropped) -> ControlResult:
        c = self.settings.controller
        ok = sol.x is not None
        if ok:
            U = sol.x[: self.nU].reshape(self.Hu, 3)
            U = np.minimum(np.maximum(U, self._u_min[:3]), self._u_max[:3])
            slack = sol.x[self.nU :]
            slack_max = float(slack.max()) if slack.size else 0.0
            status = SolveStatus.SOLVED if sol.status_val == 1 else SolveStatus.SOLVED_INACCURATE
            self._prev_plan = U
            reason = sol.status if sol.status_val in (1, 2) else f"{sol.status} (iterate used: primal residual {sol.primal_residual:.1e})"
        else:
            U = np.zeros((self.Hu, 3))
            U = np.clip(U, np.asarray(c.u_min), np.asarray(c.u_max))
            slack_max = 0.0
            status = SolveStatus.FALLBACK
            self.reset()
            reason = f"fallback (brake): {sol.status}"
        predicted = x[None, :] + self.M @ U
        return ControlResult(
            command_m_s=U[0].copy(),
            plan_u_m_s=U,
            predicted_m=predicted,
            status=status,
            solver_status=reason,
            iterations=sol.iterations,
            solve_time_s=sol.run_time_s,
            tick_time_s=time.perf_counter() - t0,
            slack_max=slack_max,
            beta=beta,
            consensus_error_m=err,
            neighbors_used=n_nbrs - dropped,
            neighbors_dropped=dropped,
        )


def uncontrolled_result(position_m: Sequence[float], Hu: int, Hp: int) -> ControlResult:
    """The 'result' of an anchor, which never moves: zero command, its position held."""
    x = np.asarray(position_m, float)
    return ControlResult(
        command_m_s=np.zeros(3),
        plan_u_m_s=np.zeros((Hu, 3)),
        predicted_m=np.repeat(x[None, :], Hp, axis=0),
        status=SolveStatus.UNCONTROLLED,
        solver_status="uncontrolled",
        iterations=0,
        solve_time_s=0.0,
        tick_time_s=0.0,
        slack_max=0.0,
        beta=0.0,
        consensus_error_m=0.0,
        neighbors_used=0,
    )
