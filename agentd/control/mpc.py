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
from collections import deque
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from .consensus import ConsensusPath
from .path import FormationPath, rotate_offsets
from .errors import InvalidSettings, InvalidState
from .geometry import closest_on_segments, packing_bound, packing_radius
from .lag import LagFit
from .prediction import hold_plan, lag_prediction, lag_step
from .penalties import avoidance_penalty, connectivity_penalty
from .qp import Pattern, make_qp
from .settings import MpcSettings
from .tuning import consensus_share_weight, still_target_share_weight
from .types import ControlResult, NeighborInfo, SolveStatus

try:  # the plane rows compiled (agentd/control/_planes.c, built by the install when a C compiler is there)
    from . import _planes
except ImportError:  # the numpy code below gives the same rows
    _planes = None
#: the compiled plane rows are built (else every controller computes them in numpy)
PLANE_ROWS_COMPILED = _planes is not None

_XY = slice(0, 2)
TUBE_MAX_FRACTION_OF_D = 0.5  #: the tube (tracking_error_m) is at most this fraction of D
#: the vehicle's acceleration bound (vehicle_a_max) falls to this fraction of itself at least
#: while the tube exceeds the buffer (a vehicle that does not follow its model), halving every
#: A_HALVING_S, and comes back over A_RECOVERY_S once the tube is within half the buffer
A_SCALE_MIN, A_HALVING_S, A_RECOVERY_S = 0.2, 0.2, 4.0
PLANE_SLACK_WEIGHT = 100.0  #: L1 weight on a plane's slack (the width it gives up), normalised cost units
PLANE_TOL_M = 2e-3  #: a solution this far (m) across a plane, beyond its allowed shortfall, is refused (the buffer is 5 cm)
ESCAPE_REACH = 2.0  #: a deadlock's sub-goal lies this many D + 2 buffer to the right of the plane that holds the agent
SMOOTHING_MAX_HORIZON_FRACTION = 0.2  #: controller.smoothing_s acts up to this fraction of the horizon Hp T
#: a plan's window before it must rest, in the model's mean velocity delays, below which
#: the operator is told (horizon_caveat)
HORIZON_LAGS = 2.0
ESCAPE_HOLD = 3  #: a sub-goal is held at most this many deadlock_s (and an agent within D of its slot waits as long before one)
ESCAPE_DONE = 0.25  #: a sub-goal is reached within this many D + 2 buffer (horizontally)
#: a moving formation: the share of a pair's spare room (beyond 2 w0) that moves from the
#: agent ahead to the agent behind, along the reference's motion (docs/controller/moving.md)
PLANE_SHARE_MOVING = 0.45
SLACK_QUADRATIC = 1.0  #: curvature on each slack (normalised cost units), see _build_pattern
QUAD_CAP = 100.0  #: largest rank-one penalty curvature, in units of the tracking Hessian's mean diagonal
#: the swirl (avoidance.swirl_deg) turns the repulsion while the formation error is above this
#: many D: the fleet's length scale, so that a formation within reach of its slots is left untouched
SWIRL_ERROR_IN_D = 1.0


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
    known: bool = True
    path_seq: int = 0


class _NotSolved(NamedTuple):
    x: None = None
    status: str = "not solved"
    status_val: int = 0
    iterations: int = 0
    run_time_s: float = 0.0
    primal_residual: float = math.nan


_NOT_SOLVED = _NotSolved()


class _AvoidanceTerm(NamedTuple):
    """What collision avoidance adds to one tick's QP besides its rows."""

    grad_xy: np.ndarray | None  #: (Hu, 2) the repulsive field's gradient on x and y (None without one)
    quad_terms: list  #: (coefficient, g (Hu, 3)): the field's rank-one curvatures
    dropped: int  #: targets beyond the slots
    kept_why: str | None = None  #: no plan may be drawn this tick: the plan in force flies on


def row_steps(count: int, Hp: int) -> np.ndarray:
    """The horizon steps (0-based) that carry the thesis's per-step rows: ``count`` distinct
    steps (0 or ``count >= Hp``: all ``Hp``), geometrically spaced from the first to the last
    and always including both; where rounding the geometric sequence repeats a step (at the
    near end, for counts above 6 of 15) the next one is taken instead (8 of 15: steps 1, 2, 3,
    4, 5, 7, 10, 15, in 1-based steps)."""
    n = Hp if count <= 0 else min(count, Hp)
    if n == 1:
        return np.array([0])
    wanted = np.round(np.geomspace(1, Hp, n)).astype(int)
    steps = np.empty(n, np.int64)
    for i, w in enumerate(wanted):  # strictly increasing, leaving room for the steps still to come
        lo = steps[i - 1] + 1 if i else 1
        steps[i] = min(max(int(w), lo), Hp - (n - 1 - i))
    return steps - 1


def reference_term(z: np.ndarray, Zc: np.ndarray | None, Hp: int, distributed: bool,
                   path: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, float, float]:
    """The tracking reference of one tick: (cvec (Hp, 3), alpha, err).

    The tracking cost is |alpha M U + cvec|^2 over the horizon: ``cvec`` is the error of
    the agent's formation point z = x - d from its reference when it does not move, ``alpha``
    the share of that error its own motion removes, ``err`` (m) its formation error now.
    ``z``: (3,) m, or (Hp+1, 3) m per step for a moving reference (in its frame);
    ``Zc``: the graph neighbours' formation points (C, Hp+1, 3) from k (None: none);
    ``path``: the predefined consensus path's window (Hp, 3) and its point now (3,), or None
    for the consensus of the neighbours' plans (thesis (4.1)); ``distributed``: their
    plans are known over the horizon, so the reference moves with them."""
    if path is not None:
        window, now = path
        return z[None, :] - window, 1.0, float(np.linalg.norm(z - now))
    # a formation that stays: z (3,), the same at every step; a moving reference (in its
    # frame, docs/controller/moving.md): z (Hp+1, 3), x(k) - R_t d_i - p_t at t = 0..Hp
    z_now, z_t = (z, z[None, :]) if z.ndim == 1 else (z[0], z[1:])  # (3,), (1 or Hp, 3)
    n = 0 if Zc is None else len(Zc)
    q_now = (z_now + (Zc[:, 0].sum(axis=0) if n else 0.0)) / (n + 1)
    dz = z_now - q_now
    err = math.sqrt(float(dz @ dz))
    if distributed and n:
        A_i = (Zc[:, 1:].sum(axis=0) + z_t) / (n + 1)
        return z_t - A_i, n / (n + 1), err
    return np.repeat(z_t - q_now[None, :], Hp // len(z_t), axis=0), 0.0 if (distributed and not n) else 1.0, err


def _slot_geometry(settings: MpcSettings) -> tuple[float, float]:
    """(w0_m, du_m_s): a pair's half-width without tube or clearance, D/2 + buffer + chord
    (m, docs/safety.md "Between the ticks"), and the widest horizontal input box per axis,
    max(u_max - u_min) (m/s), from which a plan's departure from the shifted one is bounded."""
    av, c = settings.avoidance, settings.controller
    D = av.D + av.margin
    v_xy = float(np.hypot(*np.maximum(np.abs(c.u_min), np.abs(c.u_max))[:2]))
    chord = 0.5 * (math.sqrt(D * D + (v_xy * c.T) ** 2) - D)
    du = float(np.max(np.asarray(c.u_max, float)[:2] - np.asarray(c.u_min, float)[:2]))
    return 0.5 * D + av.buffer_m + chord, du


def slot_plan(settings: MpcSettings, max_neighbors: int) -> tuple[int, float]:
    """(K, rho): the neighbour slots of one agent's QP and the trust region (m per axis,
    inf: none) that lets K hold every neighbour in reach (docs/safety.md, "Neighbour
    slots"). A plan at step t departs from the shifted one by at most dev_t = T t
    (u_max - u_min) per axis; a pair whose published plans are more than
    R_t = 2 w + 2 sqrt(2) min(rho, dev_t) apart at step t cannot come within 2 w there,
    and at most packing_bound(R, D) agents lie within R of one. Raises InvalidSettings
    (avoidance.neighbor_slots) naming the slots needed when K leaves no rho > 0."""
    av, c = settings.avoidance, settings.controller
    n = max(0, int(max_neighbors))
    K = av.neighbor_slots
    if not (av.planes and 0 < K < n):
        return n, math.inf
    D = av.D + av.margin
    w0, du = _slot_geometry(settings)
    r_full = 2.0 * w0 + 2.0 * math.sqrt(2.0) * c.T * c.Hp * du
    if packing_bound(r_full, D) <= K:
        return K, math.inf  # every neighbour in reach fits already
    rho = (packing_radius(K, D, r_full) - 2.0 * w0) / (2.0 * math.sqrt(2.0))
    if rho <= 0.0:
        need = packing_bound(2.0 * w0 * (1.0 + 1e-9), D)
        raise InvalidSettings(
            "avoidance.neighbor_slots",
            f"{K} slots cannot hold every neighbour that can be within 2 w = {2.0 * w0:.3f} m of an agent "
            f"(twice D/2 + buffer + chord, D + margin = {D:g} m): at least {need} are needed, or 0 for one per neighbour")
    return K, rho


class AgentController:
    """The MPC of agent ``agent_id``; build once, call :meth:`step` every tick.

    ``max_neighbors`` bounds how many other agents can enter one problem (the sparsity
    pattern is sized for it). ``path`` is required for the predefined-path reference and
    ``agent_index`` is this agent's row in it. ``consensus_neighbors``, the number of agents
    it listens to, lets the construction do the work the first tick would otherwise do.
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
        consensus_neighbors: int | None = None,
        moving: FormationPath | None = None,
        tracks_path: bool = False,
        one_way: Sequence[str] = (),
    ):
        self.settings = settings
        self.id = agent_id
        #: the agents joined to this one by a one-way edge of the mission's graph (a leader and
        #: its followers, agentd.agent.build.one_way_neighbours): a moving formation's plane
        #: share does not apply between them (_plane_origins)
        self.one_way = frozenset(one_way)
        self.offset_m = _finite_vec(offset_m, (3,), f"agent {agent_id}", "offset_m")
        c = settings.controller
        if c.reference == "predefined_path" and path is None:
            raise InvalidSettings("controller.reference", "predefined_path needs the mission's consensus path")
        self.path, self.agent_index = path, agent_index
        self.moving: FormationPath | None = None  #: the moving formation reference (set_path)
        self.tracks_path = False  #: the path is one of this agent's consensus neighbours
        self.path_lag_m = 0.0  #: m: how far the formation centre it sees (its own and its neighbours' points) is from the moving reference
        self.slot_lag_m = 0.0  #: m: how far this agent is from its own moving slot
        self.path_seq = 0
        self.T, self.Hp, self.Hu = c.T, c.Hp, c.Hu
        # positions x(k+t) = x(k) + F_t (v(k), w(k)) + M_t U, the velocity v behind the
        # command's lag and the velocity's (agentd/control/lag.py); with both 0, F = 0 (the
        # thesis's model). Learned only with the separating planes, whose tube covers what
        # the fit misses; the thesis's rows keep the thesis's model (velocity_tau_s, 0 by default)
        self._identify = c.identify_velocity_lag and settings.avoidance.planes
        # the model carries the velocity state (and the rest rows) when it has a lag or may learn one
        self._lag = c.velocity_tau_s > 0 or self._identify
        self._v_est = np.zeros(3)  # the model's velocity when the caller gives none (m/s, world ENU)
        self._w_step = None  # the w(k) the last step started from (advance() steps it)
        self._ahead = False  # a daemon predicts the start one tick ahead (advance()): step() then samples no fit
        self._flown_m_s = np.zeros(3)  # the command advance() was told is flown from its measurement on (m/s)
        self._w_est = np.zeros(3)  # the model's filtered command w(k) (m/s, world ENU)
        self._fit = LagFit(c.T) if self._identify else None
        self._last_v: tuple[int, np.ndarray] | None = None  # (tick, measured velocity (3,) m/s) at the last tick
        self._last_k: int | None = None  # the last tick stepped: w is carried over consecutive ticks only
        self.tau_cmd_s = 0.0  #: the command's lag the model uses now (s); 0: a first-order lag (or none)
        self._set_model(0.0, c.velocity_tau_s)
        # How far the vehicle strays from the model under the commands it was given: the
        # one-tick errors x(k) - x(k|k-1), summed over up to a horizon (the drift of a lagging
        # vehicle adds up), largest such sum (m, x-y). Its planes keep that much more room (a
        # tube around the model); zero for a vehicle that flies the model.
        self._one_tick: deque[np.ndarray] = deque(maxlen=c.Hp)  # of (2,) m, x-y world ENU, oldest first
        self._expect: tuple[int, np.ndarray] | None = None  # (tick k+1, x(k+1|k) ... x(k+Hp|k) (Hp, 3) m world ENU)
        self.tracking_error_m = 0.0  #: the tube: the planes' extra half-width for the vehicle's stray (m)
        self._stray_m = 0.0  # the largest summed one-tick stray, remembered (m)
        self._new_model = False  # the model changed this tick: its one-tick stray is the old model's
        self._err_decay = math.exp(-c.T / 2.0)  # forgets over about 2 s
        self.a_scale = 1.0  #: the share (0-1) of vehicle_a_max the rate rows allow now (_adapt_acceleration)
        self._a_down = 0.5 ** (c.T / A_HALVING_S)  # a_scale's factor per tick while the vehicle strays
        self._a_up = (1.0 - A_SCALE_MIN) * c.T / A_RECOVERY_S  # and its increment per tick once it follows
        # move suppression (controller.smoothing_s): the first differences of U, u(-1) = last command
        if c.smoothing_s > 0:
            Dm = np.eye(c.Hu) - np.eye(c.Hu, k=-1)
            self._DtD = Dm.T @ Dm
            # at most a fifth of the horizon: a plan cannot trade a change of speed against a
            # tracking gain it does not see (0.3 s over a 0.15 s horizon all but froze the agent)
            smoothing_eff_s = min(c.smoothing_s, SMOOTHING_MAX_HORIZON_FRACTION * c.Hp * c.T)
            self._smooth_factor = (smoothing_eff_s**2 / c.T) ** 2  # s^2: lam = (tracking weight) * this
        else:
            self._DtD, self._smooth_factor = None, 0.0
        self.window = np.zeros(c.Hp)
        self.window[c.Hw - 1 :] = 1.0
        self.max_neighbors = max(0, int(max_neighbors))
        self.obstacles = settings.obstacles
        #: the plane rows from the compiled kernel (agentd/control/_planes.c) where it is built;
        #: False: from the numpy code, the reference (the same rows bitwise)
        self.compiled_rows = PLANE_ROWS_COMPILED
        # the soft repulsion from a target we close on, turned counter-clockwise by swirl_deg:
        # everyone passes on the right
        th = math.radians(settings.avoidance.swirl_deg)
        self._swirl = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        # how far this agent can fly horizontally within the horizon, at its largest speed
        self._reach_m = float(np.hypot(*np.maximum(np.abs(c.u_min), np.abs(c.u_max))[:2])) * c.T * c.Hp
        self._u_min = np.tile(np.asarray(c.u_min, float), c.Hu)
        self._u_max = np.tile(np.asarray(c.u_max, float), c.Hu)
        self._prev_plan = np.zeros((c.Hu, 3))
        self._relaxed_m = 0.0
        # deadlock watch (planes): the best error and its tick, the plane binding at step 1
        self._best_err, self._best_k = math.inf, 0
        self._escape_until: int | None = None
        self._escape_goal = np.zeros(3)
        self._slot_ids: list[str] = []  # the neighbour in each avoidance slot, this tick
        self.escapes = 0  #: sub-goals taken to leave a deadlock
        # what this agent last published (tick, position, plan): its neighbours' view of it,
        # from which the separating planes are drawn (None: no plan out, or not last tick)
        # (k, x, plan, path): the last plan published, its start and its positions at steps 1..Hp
        self._pub: tuple[int, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._last_cmd = np.zeros(3)
        av = settings.avoidance
        D = av.D + av.margin
        # (a pair's chord between the ticks is in _slot_geometry, docs/safety.md "Between the ticks")
        v_xy = float(np.hypot(*np.maximum(np.abs(c.u_min), np.abs(c.u_max))[:2]))  # m/s
        self._restore_m = v_xy * c.T  # the width a plane asks back per tick at most (one tick at full speed)
        self._chord_post_m = np.array([math.sqrt((D + ob.radius_m) ** 2 + (0.5 * v_xy * c.T) ** 2) - (D + ob.radius_m)
                                       for ob in settings.obstacles], float)  # (P,) m
        self._post_xy = np.array([ob.center_xy_m for ob in settings.obstacles], float).reshape(-1, 2)  # (P, 2) m
        self._post_r = np.array([ob.radius_m for ob in settings.obstacles], float)  # (P,) m
        th = math.radians(av.right_hand_deg)
        self._rh_cos, self._rh_sin = math.cos(th), math.sin(th)
        self._plan_slots(av, c)
        self._build_pattern()
        self.set_path(moving, tracks_path)
        if consensus_neighbors and c.weights_tau_s > 0 and not c.adaptive_beta.enabled and c.architecture == "distributed":
            # the weights from the convergence time are a root search, cached per fleet size:
            # done now for the graph this agent flies, not on its first tick (a deadline)
            n = int(consensus_neighbors)
            n += max(1, n) if self.tracks_path else 0  # the path weighs as much as the neighbours (_moving_points)
            consensus_share_weight(c.T, c.Hp, c.Hu, c.Hw, c.weights_tau_s, n, at_rest=av.planes, smooth_factor=self._smooth_factor)
            if self._lag:
                still_target_share_weight(c.T, c.Hp, c.Hu, c.Hw, c.weights_tau_s, n, at_rest=av.planes)

    def _plan_slots(self, av, c) -> None:
        """The neighbour slots K and the trust region rho (m per axis; inf: none) they need (slot_plan)."""
        self._w0_m, du = _slot_geometry(self.settings)  # m (no tube or clearance), m/s per axis
        self._du_m_s = du
        #: (Hp,) m: the most a plan's position at step t+1 can differ per axis from the shifted plan's
        self._dev_m = c.T * (np.arange(self.Hp) + 1.0) * du
        self._steps_row = np.arange(self.Hp)[None, :]  # (1, Hp): the step index, for picking per step
        self._roll_idx: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}  # (L, age) -> the rollouts' input indices
        self._nbr_pos: np.ndarray | None = None  # (J, 3) the neighbours' positions of this tick, stacked
        self._slot_nbr: np.ndarray | None = None  # (K, Hp) the neighbour in each slot at each step (-1: none)
        self._rate_steps = np.empty((max(self.Hu - 1, 0), 3))  # the input-rate rows' bounds of this tick
        self._held_steps = np.arange(1.0, self.Hp + 1.0)[:, None]  # (Hp, 1): 1, 2, ... steps past a path's end
        self._k, self._rho_m = slot_plan(self.settings, self.max_neighbors)

    # ------------------------------------------------------------------ layout
    def _build_pattern(self) -> None:
        s, Hp, Hu = self.settings, self.Hp, self.Hu
        nU = 3 * Hu
        av, cn, ws = s.avoidance, s.connectivity, s.workspace
        self._n_targets = self._k + len(self.obstacles)
        if av.hard_form == "per_step":
            self._av_steps = row_steps(av.hard_steps, Hp)
        else:
            self._av_steps = np.arange(Hp)
        self._av_per = 1 if av.hard_form == "average" else len(self._av_steps)
        self._n_av = self._n_targets * self._av_per if av.hard else 0  # avoidance rows
        # the planes: one slack per target slot, in all its rows, each row's coefficient its
        # own shortfall (_fill_plane_rows); the thesis's rows: one slack per row, since a
        # slot's one slack at coefficient 1 would give every row of the slot what its worst
        # row needs (docs/safety.md, "The thesis's formulation")
        self._n_av_slack = (self._n_targets if av.planes else self._n_av) if av.hard else 0
        self._n_cn = self.max_neighbors if cn.hard else 0
        # input-rate rows |u(s) - u(s-1)| <= a_max T, s = 1..Hu-1 (s = 0 is in the box bounds):
        # a_max, or vehicle_a_max while the model has a lag (a_now in step)
        c = s.controller
        self._rate = c.a_max > 0 or (c.vehicle_a_max > 0 and self._lag)
        self._n_rate = 3 * (Hu - 1) if self._rate else 0
        # planes with a lagging vehicle: at rest means its velocity is zero too, v(k+Hu-1) = 0
        # (and, when the model may learn a command lag, its filtered command w too)
        self._n_rest = (6 if self._identify else 3) if (av.planes and self._lag and Hu >= 2) else 0
        # the trust region of fewer neighbour slots than neighbours: |x_a(t) - shifted_a(t)| <= rho
        # per horizontal axis a and step t (_plan_slots)
        self._n_tr = 2 * Hp if math.isfinite(self._rho_m) else 0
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
        self._ws_t = np.array([t for t, _a, _s in ws_rows], np.int64)
        self._ws_axis = np.array([a for _t, a, _s in ws_rows], np.int64)
        self._ws_lower = np.array([sd < 0 for _t, _a, sd in ws_rows], bool)
        self._ws_limit = np.array([ws.min_m[a] if sd < 0 else ws.max_m[a] for _t, a, sd in ws_rows], float)
        self._n_ws_slack = Hp if ws_rows else 0
        n_slack = self._n_ws_slack + self._n_av_slack + self._n_cn
        self.nU, self.n_slack = nU, n_slack
        n = nU + n_slack
        # slack column offsets
        self._col_ws = nU
        self._col_av = nU + self._n_ws_slack
        self._col_cn = self._col_av + self._n_av_slack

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
        m = nU + n_slack + len(ws_rows) + self._n_av + self._n_cn + self._n_rate + self._n_rest + self._n_tr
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
        # the planes: every row of slot j holds column col_av + j; the thesis's rows: row k, col_av + k
        per_slack = self._av_per if av.planes else 1  # rows sharing one slack
        av_c = np.concatenate([np.r_[xy_cols, self._col_av + k // per_slack] for k in range(self._n_av)]) if self._n_av else np.zeros(0, np.int64)
        self._A_av = A.add(av_r, av_c)
        r += self._n_av
        self._row_cn = r
        cn_r = np.repeat(r + np.arange(self._n_cn), 3 * Hu + 1)
        cn_c = np.concatenate([np.r_[np.arange(nU), self._col_cn + k] for k in range(self._n_cn)]) if self._n_cn else np.zeros(0, np.int64)
        self._A_cn = A.add(cn_r, cn_c)
        r += self._n_cn
        self._row_rate = r
        rate_r = np.repeat(r + np.arange(self._n_rate), 2)
        rate_c = np.array([[3 * sidx + a - 3, 3 * sidx + a] for sidx in range(1, Hu) for a in range(3)]).ravel() if self._n_rate else np.zeros(0, np.int64)
        self._A_rate = A.add(rate_r, rate_c)
        r += self._n_rate
        self._row_rest = r
        rest_r = np.repeat(r + np.arange(self._n_rest), Hu - 1)
        rest_c = np.array([3 * sidx + a % 3 for a in range(self._n_rest) for sidx in range(Hu - 1)], np.int64)
        self._A_rest = A.add(rest_r, rest_c)
        r += self._n_rest
        self._row_tr = r  # row 2 t + a: step t, axis a (x, y)
        tr_r = np.repeat(r + np.arange(self._n_tr), Hu)
        tr_c = np.array([3 * sidx + a for _t in range(Hp) for a in (0, 1) for sidx in range(Hu)], np.int64) if self._n_tr else np.zeros(0, np.int64)
        self._A_tr = A.add(tr_r, tr_c)
        r += self._n_tr
        self._A_pattern = A
        self.m = m

        # constant values
        Av = np.zeros(A.nnz)
        Av[self._A_box] = 1.0
        Av[self._A_slack] = 1.0
        Av[self._A_rate] = np.tile([-1.0, 1.0], self._n_rate)
        self._A_vals = Av
        self._write_model_rows()
        self._P_vals = np.zeros(P.nnz)
        self._P_vals[self._P_slack] = SLACK_QUADRATIC
        self._P_key = None  # the tracking Hessian P holds now (_tracking_hessian's key)
        self._l = np.full(m, -np.inf)
        self._u = np.full(m, np.inf)
        self._l[:nU], self._u[:nU] = self._u_min, self._u_max
        if av.planes:  # every plan ends at rest: the shifted plan then stays safe one step longer
            self._l[nU - 3 : nU] = self._u[nU - 3 : nU] = 0.0
        self._l[nU : nU + n_slack] = 0.0
        if av.planes:  # a slot's slack is a fraction of the shifted plan's shortfalls (_fill_plane_rows), 0 at first
            self._u[self._col_av : self._col_av + self._n_av_slack] = 0.0
        # per plane row, written in place every tick (_fill_plane_rows): how far the shifted
        # plan falls short of the width asked (scaled row units: the row's slack coefficient),
        # and how far the width asked lies below w (m); a row's norm before scaling is |M_t| (_M_norm)
        self._plane_short_scaled = np.zeros(self._n_av)
        self._plane_below_m = np.zeros(self._n_av)
        self._q = np.zeros(n)
        self._q[nU:] = self.settings.controller.solver.slack_weight
        if av.planes:  # taking width back: an exact penalty still (the tracking pull's multipliers
            # on unit rows of the normalised cost stay well below it), and ADMM converges far faster
            self._q[self._col_av : self._col_av + self._n_av_slack] = 0.0  # W times the slot's summed shortfall, per tick
        # DAQP solves the thesis's per-row slacks a few at a time (qp.SlackSet: the same optimum).
        # Not the planes': they are few, one per slot, and in use on many ticks by design (a
        # plan short of a plane starts with its shortfall as slack); the same answers (to 4e-9
        # on grid-shape-n20-s0) but a different flight in a crowd, for little speed
        self._qp = make_qp(P, A, self.settings.controller.solver, slacks=None if av.planes else np.arange(nU, n))
        self._scale = 1.0

    @property
    def slack_set_stages(self) -> dict[str, int] | None:
        """The solves each stage of DAQP's slack set answered so far (qp.SlackSet), or None
        where the whole QP is solved every tick."""
        ss = self._qp.slack_set
        return None if ss is None else ss.counts()

    @property
    def _model_lags(self) -> bool:
        """The prediction model has a velocity lag now (set, or learned): a vehicle, not the
        kinematic point; the vehicle class's rate bound and a post's second buffer apply."""
        return self.tau_s > 0

    @property
    def may_take_a_command_lag(self) -> bool:
        """True when the model may come to have a command lag (only the lag fit brings one):
        :func:`agentd.control.prediction.preload` is then worth calling before flight."""
        return self._identify

    def _set_model(self, tau_cmd_s: float, tau_s: float) -> None:
        """Fly the model with the command's lag ``tau_cmd_s`` and the velocity's ``tau_s`` (s)
        from now on (:func:`agentd.control.prediction.lag_prediction`): M, the free responses
        and the rows built from them (workspace, rest)."""
        c = self.settings.controller
        if tau_s <= 0.0:  # a lag on the command alone is the first-order lag
            tau_cmd_s, tau_s = 0.0, max(tau_cmd_s, 0.0)
        self.tau_s = float(tau_s)  #: the velocity's lag the model uses now (s)
        self.tau_cmd_s = float(tau_cmd_s)
        self._pred = lag_prediction(c.T, c.Hp, c.Hu, self.tau_cmd_s, self.tau_s)
        self.M = self._pred.M
        # one tick of the model's state s = (v, w) per axis: s(k+1) = A s(k) + B u(k), A (2, 2), B (2,)
        self._step_A, self._step_B, self._step_C, self._step_D = lag_step(c.T, self.tau_cmd_s, self.tau_s)
        self._Mt = np.ascontiguousarray(self.M.T)  # (Hu, Hp)
        self._model_key = (self.tau_cmd_s, self.tau_s)  # what the cached Hessian was built for
        self._H_key = None
        if hasattr(self, "_A_vals"):
            self._write_model_rows()
        self._horizon_caveat = self._judge_horizon()

    def _tracking_hessian(self, alpha: float, beta: float, lam: float) -> np.ndarray:
        """H_U per axis, 2 (alpha^2 beta M'WM + gamma I + lam D'D) (Hu, Hu), the same while
        the weights and the model are (most ticks): kept, not rebuilt. Read-only."""
        key = (alpha, beta, lam, self._model_key)
        if self._H_key != key:
            MtWM = (self._Mt * self.window[None, :]) @ self.M  # M' W M for beta = 1
            H = 2.0 * (alpha * alpha * beta * MtWM + self.settings.controller.gamma * np.eye(self.Hu))
            if self._DtD is not None:
                H += 2.0 * lam * self._DtD
            H.setflags(write=False)
            self._H_key, self._H_axis = key, H
            self._H_trace = float(np.trace(H))
        return self._H_axis

    def _write_model_rows(self) -> None:
        """The constraint values that depend on the model: workspace rows (scaled to unit
        gradient) and the rest rows v(k+Hu-1) = 0, then w(k+Hu-1) = 0, per axis, each group in
        force only when the model has that state (without a lag u(k+Hu-1) = 0, a box bound,
        is rest; without a command lag w is the command itself)."""
        Hu = self.Hu
        self._ws_scale = np.array([1.0 / np.linalg.norm(self.M[t]) for t, _a, _s in self._ws_rows])
        ws_vals = []
        for (t, _a, side), sc in zip(self._ws_rows, self._ws_scale):
            ws_vals += list(self.M[t] * sc) + [1.0 if side < 0 else -1.0]
        self._A_vals[self._A_ws] = ws_vals
        has_state = np.repeat([self._model_lags, self.tau_cmd_s > 0], 3)[: self._n_rest]  # (n_rest,): v rows, then w rows
        coef = np.concatenate([np.tile(self._pred.V[Hu - 1, : Hu - 1], 3), np.tile(self._pred.W[Hu - 1, : Hu - 1], 3)])
        self._A_vals[self._A_rest] = np.where(np.repeat(has_state, Hu - 1), coef[: self._n_rest * (Hu - 1)], 0.0)
        self._rest_on = has_state
        # (Hp,): |M_t|, a plane row's norm before scaling (|n_t' M_t| for a unit normal n_t)
        self._M_norm = np.maximum(np.linalg.norm(self.M, axis=1), 1e-12)
        self._M_unit = self.M / self._M_norm[:, None]  # (Hp, Hu): a plane row's gradient is n_t (x) M_t / |M_t|
        if self._n_tr:  # rows scaled to unit gradient, as the workspace's
            self._A_vals[self._A_tr] = np.repeat(self._M_unit, 2, axis=0).ravel()

    def _identify_lag(self, k: int, v: np.ndarray, flown_m_s: np.ndarray) -> None:
        """One sample of the lag's fit (agentd/control/lag.py) from the velocity ``v`` (3,)
        measured at tick k and ``flown_m_s`` (3,), the command flown since the measurement of
        tick k - 1; the model follows the fit's best pair."""
        # a tick without a measurement (hold, a lost driver) breaks the chain of ticks, and
        # the fit skips the sample that spans it
        prev, self._last_v = self._last_v, (k, v.copy())
        if prev is None or prev[0] != k - 1:
            self._fit.restart(v)  # the first tick, or after a gap: the command flown in between is unknown
            return
        self._fit.sample(prev[1], v, flown_m_s)
        pair = self._fit.best((self.tau_cmd_s, self.tau_s))
        if pair is not None:
            self._set_model(*pair)
            # a new model, a new tube: the strays measured against the old one say nothing
            # of this one's (what the old plan, flown under the new model, loses against the
            # path it promised is still measured this tick: the tube's gap term)
            self._one_tick.clear()
            self._stray_m = 0.0
            self._new_model = True
        # the fit filters every candidate's command already: the model's own w is its candidate's
        self._w_est = self._fit.w(self.tau_cmd_s)

    # ------------------------------------------------------------------ public
    def horizon_caveat(self) -> str | None:
        """What to tell the operator when the model lags and the plans are too short for it,
        else None (:meth:`_judge_horizon`, once per model)."""
        return self._horizon_caveat

    def _judge_horizon(self) -> str | None:
        """The caveat of :meth:`horizon_caveat` for the model flown now. With the planes
        every plan ends at rest, its velocity 0 at step Hu - 1: a plan has (Hu - 1) T seconds to gather speed and brake again, and the model's velocity
        follows its command with a mean delay of tau_cmd + tau (the centroid of the two
        lags' impulse response). A window under twice that delay leaves a plan no time to do
        both. On the 12-state quadrotor such fleets formed in 7 of 18 runs, and from twice
        on in 14 of 15 (docs/results/generalization.md, "On another clock": a rule of thumb
        measured on those runs, not a bound). The kinematic point is not judged: it brakes
        at once."""
        if not (self.settings.avoidance.planes and self._model_lags):
            return None
        c = self.settings.controller
        delay = self.tau_cmd_s + self.tau_s
        window = (self.Hu - 1) * c.T
        if window >= HORIZON_LAGS * delay - 1e-9:
            return None
        hu = math.ceil(HORIZON_LAGS * delay / c.T - 1e-9) + 1
        lag = f"{self.tau_s:.2f} s" + (f" after {self.tau_cmd_s:.2f} s on the command" if self.tau_cmd_s > 0 else "")
        return (f"controller.Hu = {self.Hu} steps at T = {c.T:g} s: every plan ends at rest {window:.2f} s ahead, less "
                f"than twice the vehicle's mean delay of {delay:.2f} s (its velocity lags {lag}), so a plan has no "
                f"time to gather speed and brake again and fleets stall or crawl; give a control horizon of at least "
                f"{hu * c.T:.2f} s (controller.control_horizon_s = {hu * c.T:.2f} in place of Hu, or Hu = {hu} with Hp >= Hu)")

    def reset(self) -> None:
        """Forget the previous plan (after a fallback, a restart or a formation change)."""
        self._prev_plan = np.zeros((self.Hu, 3))
        self._pub = None
        self._best_err, self._escape_until = math.inf, None

    _TICK_STATE = ("_prev_plan", "_pub", "_last_cmd", "_expect", "_v_est", "_w_est", "_w_step", "_last_k",
                   "_stray_m", "_new_model", "tracking_error_m", "_best_err", "_best_k", "_escape_until",
                   "_escape_goal", "escapes", "a_scale")

    def checkpoint(self) -> dict:
        """What a tick changes in this controller, to :meth:`restore` if its answer is never
        flown nor published (a daemon's late tick). The lag fit's sample is kept: it is a
        measurement, not a plan."""
        cp = {name: getattr(self, name) for name in self._TICK_STATE}
        cp["_one_tick"] = list(self._one_tick)
        cp["model"] = (self.tau_cmd_s, self.tau_s)
        return cp

    def restore(self, cp: dict, flown_m_s: Sequence[float] | None = None) -> None:
        """Back to ``cp`` (from :meth:`checkpoint`): as if the tick had not run. ``flown_m_s``
        is the command the vehicle flew instead (the input-rate rows start from it)."""
        for name in self._TICK_STATE:
            setattr(self, name, cp[name])
        self._one_tick.clear()
        self._one_tick.extend(cp["_one_tick"])
        if (self.tau_cmd_s, self.tau_s) != cp["model"]:
            self._set_model(*cp["model"])
        if flown_m_s is not None:
            self._last_cmd = np.array(flown_m_s, dtype=float)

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

    def advance(self, k: int, position_m: Sequence[float], velocity_m_s: Sequence[float] | None,
                u_m_s: Sequence[float]) -> tuple[np.ndarray, np.ndarray | None]:
        """Where the vehicle will be one period after the measurement of grid tick ``k``
        (``position_m``, ``velocity_m_s``), flying the command ``u_m_s`` sent for that
        period: the start of the plan a daemon computes during the period, for tick k + 1
        (agentd/runtime/daemon.py, "One tick ahead"). Returns (position, velocity) at k + 1, the
        velocity None when the model has no lag.

        The kinematic point is exact: x + T u. A model with a velocity lag steps its state
        (v, w) once, w being the filtered command the model used at its last step; the lag
        fit (``controller.identify_velocity_lag``) takes its sample here, from the measured
        velocities of consecutive ticks and the command flown between them, and
        :meth:`step` then does not sample the velocity it is given (a prediction)."""
        x = _finite_vec(position_m, (3,), f"agent {self.id}", "position_m")
        u = _finite_vec(u_m_s, (3,), f"agent {self.id}", "u_m_s")
        T = self.settings.controller.T
        if not self._lag:
            return x + T * u, None
        v = self._v_est if velocity_m_s is None else _finite_vec(velocity_m_s, (3,), f"agent {self.id}", "velocity_m_s")
        self._ahead = True
        if self._identify and velocity_m_s is not None:
            self._identify_lag(k, v, self._flown_m_s)
            self._flown_m_s = u.copy()
            w = self._fit.w(self.tau_cmd_s)  # w(k): the fit filters every candidate's command
        else:
            w = v if self._w_step is None else self._w_step  # w(k), as the model's last step used it
        s0 = np.array([v, w])  # (2, 3): v(k), w(k)
        x1 = x + self._step_C @ s0 + self._step_D * u
        s1 = self._step_A @ s0 + np.outer(self._step_B, u)
        self._w_est = s1[1]  # w(k + 1), which step(k + 1) starts from
        return x1, s1[0]

    def set_offset(self, offset_m: Sequence[float]) -> None:
        self.offset_m = _finite_vec(offset_m, (3,), f"agent {self.id}", "offset_m")

    def set_path(self, path: FormationPath | None, tracks: bool | None = None, seq: int = 0) -> None:
        """Fly the formation along ``path`` (None: a formation that stays where it forms).
        ``tracks``: this agent's consensus holds the path as one more neighbour (a leader);
        otherwise it follows its neighbours in the path's frame. None keeps the choice."""
        if path is not None and self.settings.controller.reference == "predefined_path":
            raise InvalidSettings("controller.reference", "a moving formation reference needs local_consensus "
                                                          "(the predefined path is the thesis's static one)")
        self.moving = path
        self.path_seq = int(seq)  #: which path this is (0: the mission's; NeighborInfo.path_seq)
        if tracks is not None:
            self.tracks_path = bool(tracks)
        self.path_lag_m = self.slot_lag_m = 0.0
        self._path_dirs = np.zeros((self.Hp, 2))  # (Hp, 2): the reference's horizontal direction at steps 1..Hp

    def _moving_points(self, k: int, x: np.ndarray, futures: np.ndarray, nbrs: Sequence[_Neighbor],
                       cons: list[int]) -> tuple[np.ndarray, np.ndarray | None]:
        """(z (Hp+1, 3), Zc (C', Hp+1, 3) or None): this agent's and its graph neighbours'
        formation points x - R(theta_t) d - p_t at ticks k..k+Hp in the moving frame; the
        path, when this agent tracks it, is one more neighbour whose point is 0."""
        P_wide, th_wide = self.moving.frame(k - 1, self.Hp + 3)  # ticks k-1 .. k+Hp+1
        before = P_wide[:2] + rotate_offsets(self.offset_m, th_wide[:2])  # the slot at k-1 and k
        self._slot_velocity_before = (before[1] - before[0]) / self.T  # (3,) m/s: the slot's motion into tick k
        P, th = P_wide[1:-1].copy(), th_wide[1:-1].copy()  # ticks k .. k+Hp
        step = P_wide[1:, :2] - P_wide[:-1, :2]  # (Hp+2, 2) m: the reference's motion into ticks k .. k+Hp+1
        norm = np.sqrt((step * step).sum(axis=1))
        dirs = np.where(norm[:, None] > 1e-12, step / np.maximum(norm, 1e-12)[:, None], 0.0)
        # the planes share by the motion into steps 1..Hp, where it is the same a tick before
        # and after: two agents whose references are a tick apart (a start tick rounded the
        # other way) still share alike; at a corner, a start or a stop they draw the midpoint
        same = (np.abs(dirs[1:-1] - dirs[:-2]).max(axis=1) < 1e-9) & (np.abs(dirs[1:-1] - dirs[2:]).max(axis=1) < 1e-9)
        self._path_dirs = np.where(same[:, None], dirs[1:-1], 0.0)  # (Hp, 2)
        steps = np.arange(self.Hp + 1)
        rest = self.settings.avoidance.planes  # plans of the planes come to rest at their step Hu-1
        # A plan that comes to rest is compared with its reference brought to rest with it,
        # else it would run ahead to meet a reference that moves on beyond its rest (0.15 m
        # at 1 m/s, measured); a neighbour's plan of `age` ticks ago rests `age` steps sooner
        held = np.minimum(steps, self.Hu - 1) if rest else steps
        slot = P[held] + rotate_offsets(self.offset_m, th[held])  # (Hp+1, 3) m: this agent's slot at k..k+Hp
        z = x[None, :] - slot
        self._slot_velocity = (slot[1 : self.Hu + 1] - slot[: self.Hu]) / self.T  # (Hu, 3) m/s
        lag_sum, lag_n = z[0].copy(), 1
        self.slot_lag_m = float(np.linalg.norm(z[0]))
        rows = []
        if cons:
            off = np.array([nbrs[i].offset_m for i in cons])  # (C, 3)
            if rest:
                ages = np.array([nbrs[i].age_ticks if nbrs[i].plan_u_m_s is not None else self.Hu for i in cons])
                idx = np.minimum(steps[None, :], np.maximum(self.Hu - 1 - ages, 0)[:, None])  # (C, Hp+1)
            else:
                idx = np.broadcast_to(steps, (len(cons), self.Hp + 1))
            turned = rotate_offsets(off[:, None, :], th[idx])  # (C, Hp+1, 3) m
            rows.append(futures[np.asarray(cons, dtype=np.int64)] - turned - P[idx])
            lag_sum, lag_n = lag_sum + rows[-1][:, 0].sum(axis=0), lag_n + len(cons)
        # the formation centre this agent sees (its own and its graph neighbours' formation
        # points) from the reference: a fleet parting around a post keeps it, a fleet held up
        # by one falls behind (agentd.agent.moving.BlockedWatch)
        self.path_lag_m = float(np.linalg.norm(lag_sum / lag_n))
        if self.tracks_path:
            # the path weighs as much as the neighbours together: a leader of many is not
            # held to their lag (as one neighbour among n, 1/(n+1) of its pull, the fleet
            # fell behind a 1 m/s reference by 0.5 m and more, measured)
            rows.append(np.zeros((max(1, len(cons)), self.Hp + 1, 3)))
        return z, (np.concatenate(rows) if rows else None)

    def step(self, k: int, position_m: Sequence[float], neighbors: Sequence[NeighborInfo],
             velocity_m_s: Sequence[float] | None = None) -> ControlResult:
        """One control tick: build the QP for x_i(k) and the neighbours, solve, return u(k|k).

        ``velocity_m_s``: the vehicle's measured velocity, used when the model has a velocity
        lag (controller.velocity_tau_s > 0); without it the model's own estimate is used.

        The QP is assembled term by term, each from one method: the tracking reference
        (:func:`reference_term`, then :meth:`_tracking_cost`), collision avoidance
        (:meth:`_avoidance_term`), connectivity (:meth:`_connectivity_term`) and the workspace
        (:meth:`_workspace_bounds`); each returns its cost contribution and writes its rows
        in the fixed pattern."""
        t0 = time.perf_counter()
        self._relaxed_m = 0.0
        self._relaxed_rows = False
        x = _finite_vec(position_m, (3,), f"agent {self.id}", "position_m")
        v0, fv, s0 = self._free_response(k, velocity_m_s)
        base = x[None, :] + fv  # (Hp, 3) or (1, 3): the free response
        # the previous plan shifted by one tick: the warm start, the linearisation point, and
        # (flown on from where the vehicle is) the path the planes' recursive feasibility rests on
        # by as many ticks as passed since it was published: a daemon that skipped grid times
        # flew the plan's inputs for them (its watchdog), so what is left of the plan is this
        gone = 1 if self._pub is None else max(1, k - self._pub[0])
        shifted = hold_plan(self._prev_plan, self.Hu, gone)  # (Hu, 3)
        own_shifted = base + self.M @ shifted  # (Hp, 3)
        self._update_tube(k, x, own_shifted)
        nbrs = self._check_neighbors(neighbors)
        s, c = self.settings, self.settings.controller
        Hu = self.Hu

        # ---- neighbour predictions: (J, Hp+1, 3) rows k..k+Hp
        distributed = c.architecture == "distributed"
        futures = self._neighbor_futures(nbrs, distributed)
        cons = [i for i, nb in enumerate(nbrs) if nb.consensus]

        # ---- tracking reference and its cost
        path = (self.path.window(self.agent_index, k, self.Hp), self.path.at(k)[self.agent_index]) \
            if c.reference == "predefined_path" else None
        Zc = None
        if self.moving is not None:  # formation points in the moving reference's frame, k..k+Hp
            z, Zc = self._moving_points(k, x, futures, nbrs, cons)
        else:
            z = x - self.offset_m
            if cons:  # the graph neighbours' formation points z_j = x_j - offset_j, k..k+Hp: (C, Hp+1, 3)
                Zc = futures[np.asarray(cons, dtype=np.int64)] - np.array([nbrs[i].offset_m for i in cons])[:, None, :]
        cvec, alpha, err = reference_term(z, Zc, self.Hp, distributed, path)
        if self._escape_until is not None and k < self._escape_until:
            # deadlock: steer for the sub-goal on the right of the plane that holds us back
            cvec = np.repeat((x - self._escape_goal)[None, :], self.Hp, axis=0)
            alpha = 1.0
        if self._lag:
            cvec = cvec + alpha * fv  # the tracking error of the free response
        beta, H_axis, f = self._tracking_cost(cvec, alpha, err, 0 if Zc is None else len(Zc))

        # ---- linearisation point
        if s.avoidance.linearization == "shifted_plan":
            U0, own = shifted, own_shifted  # (Hp, 3) predicted own positions at U0
        else:
            U0 = np.zeros((Hu, 3))
            own = np.broadcast_to(base, (self.Hp, 3))

        # ---- avoidance, connectivity, workspace
        av_term = self._avoidance_term(k, x, base, nbrs, futures, own, own_shifted, U0, err)
        if av_term.kept_why is not None:
            return self._finish(None, k, x, base, v0, shifted, t0, beta, err, len(nbrs), av_term.dropped,
                                kept_why=av_term.kept_why)
        if av_term.grad_xy is not None:
            f[:, _XY] += av_term.grad_xy
        quad_terms = av_term.quad_terms  # the connectivity term appends its own
        cn_grad = self._connectivity_term(futures, cons, own, U0, quad_terms)
        if cn_grad is not None:
            f += cn_grad
        self._workspace_bounds(base)

        # ---- the objective, the input bounds, the solve
        update_P = self._objective(H_axis, quad_terms, f)
        self._input_bounds(s0, shifted)
        sol = self._solve(shifted, update_P)
        if s.avoidance.planes and s.avoidance.deadlock_s > 0:
            self._watch_deadlock(k, x, err, sol)
        return self._finish(sol, k, x, base, v0, shifted, t0, beta, err, len(nbrs), av_term.dropped)

    # ----------------------------------------------------------------- the terms of one tick
    def _free_response(self, k: int, velocity_m_s) -> tuple[np.ndarray, np.ndarray | float, np.ndarray | None]:
        """(v0, fv, s0): the velocity the model starts from, where the vehicle coasts with no
        new input relative to where it is ((Hp, 3), or 0.0 without a lag model), and the lag
        model's state (v, w) ((2, 3), None without one). Updates the lag estimates."""
        if not self._lag:
            return np.zeros(3), 0.0, None
        v0 = self._v_est if velocity_m_s is None else _finite_vec(velocity_m_s, (3,), f"agent {self.id}", "velocity_m_s")
        if self._identify and velocity_m_s is not None and not self._ahead:
            # u(k-1) is the command this controller gave last tick, which the batch simulator flies
            self._identify_lag(k, v0, self._last_cmd)
        if self._last_k is None or self._last_k != k - 1:
            # no chain of commands to filter (the first tick, after a hold): as in steady flight
            self._w_est = v0.copy()
        s0 = np.array([v0, self._w_est])  # (2, 3): v(k), w(k)
        self._w_step = self._w_est.copy()
        return v0, self._pred.F @ s0, s0

    def _update_tube(self, k: int, x: np.ndarray, own_shifted: np.ndarray) -> None:
        """tracking_error_m, the tube the planes keep clear of: how far the vehicle strayed
        from what it promised, remembered over about 2 s, and how far the old plan flown on
        from where the vehicle really is strays from the path it promised."""
        gap_m = 0.0
        if self._expect is not None and self._expect[0] == k:
            prev_path = self._expect[1]  # (Hp, 3): x(k|k-1) ... x(k+Hp-1|k-1)
            e1_xy = x[:2] - prev_path[0, :2]
            if self._new_model:  # a stray from the old model's prediction: this tick's alone
                self._new_model = False
            else:
                self._one_tick.append(e1_xy)
                sums = np.cumsum(np.asarray(self._one_tick)[::-1], axis=0)  # (L, 2): the last 1, 2, ... errors summed
                # the strays shown: remembered over about 2 s, since what a vehicle did it does again
                self._stray_m = max(float(np.sqrt((sums * sums).sum(axis=1).max())), self._stray_m * self._err_decay)
            # and how far the old plan, flown on from where the vehicle really is (its velocity
            # too), strays from the path it promised: the width the planes' rows can lose at
            # once, to which the next tick's stray adds (docs/safety.md, "Vehicles that lag").
            # This tick's alone: the next tick's plan is drawn from what it publishes now
            gap = own_shifted[: self.Hp - 1, :2] - prev_path[1:, :2]
            if len(gap):
                e1 = math.sqrt(float(e1_xy @ e1_xy))
                gap_m = float(np.sqrt((gap * gap).sum(axis=1).max())) + e1
        else:
            self._stray_m *= self._err_decay
        # capped: a vehicle that strays further from its plan (a position fix that jumps) is
        # beyond what a tube can cover (docs/safety.md), and a wider one only stalls the fleet
        self.tracking_error_m = min(TUBE_MAX_FRACTION_OF_D * self.settings.avoidance.D, max(self._stray_m, gap_m))
        self._adapt_acceleration()

    def _adapt_acceleration(self) -> None:
        """A vehicle whose stray from the model (the tube) exceeds the buffer does not follow
        its commands as the model says, most often because its own loop saturates (a tilt
        limit) on changes the model takes in its stride; the commands then change more
        slowly, down to A_SCALE_MIN of vehicle_a_max, until it follows again (the tube within
        half the buffer). Only the vehicle class's bound adapts: a mission's own a_max is
        kept. Private to this agent: the rate rows are not part of what the planes share,
        and a tick whose shifted plan changes faster than the new bound is solved as when
        the model changes (docs/safety.md, "Vehicles that lag")."""
        c = self.settings.controller
        if not (self._model_lags and c.a_max <= 0 < c.vehicle_a_max):
            return
        b = max(self.settings.avoidance.buffer_m, 0.01)
        if self.tracking_error_m > b:
            self.a_scale = max(A_SCALE_MIN, self.a_scale * self._a_down)
        elif self.tracking_error_m < 0.5 * b:
            self.a_scale = min(1.0, self.a_scale + self._a_up)

    def _tracking_cost(self, cvec: np.ndarray, alpha: float, err: float, n_cons: int) -> tuple[float, np.ndarray, np.ndarray]:
        """(beta, H_axis, f): the tracking weight, the tracking Hessian per axis (Hu, Hu) and
        the linear term (Hu, 3) of alpha^2 beta |M U + cvec / alpha|_W^2 + gamma |U|^2 + the
        move suppression."""
        s, c = self.settings, self.settings.controller
        beta = c.adaptive_beta.beta(err) if c.adaptive_beta.enabled else c.beta
        beta_own = beta  # the weight on the error the agent's own motion removes (move suppression's scale)
        if c.weights_tau_s > 0 and not c.adaptive_beta.enabled and 0.0 < alpha < 1.0:
            # weights from the convergence time, distributed: solved for this agent's share of
            # the consensus reference, so that a fleet's formation error decays in tau at any
            # T, horizon and fleet size
            if self._model_lags:
                # a vehicle that lags cannot fly the fleet's loop at that rate without its commands
                # outrunning it (docs/controller/measurements.md)
                beta = still_target_share_weight(c.T, self.Hp, self.Hu, c.Hw, c.weights_tau_s, n_cons,
                                                 at_rest=s.avoidance.planes)
            else:
                beta = consensus_share_weight(c.T, self.Hp, self.Hu, c.Hw, c.weights_tau_s, n_cons,
                                              at_rest=s.avoidance.planes, smooth_factor=self._smooth_factor)
            beta_own = beta * alpha * alpha
        lam = beta_own * self._smooth_factor  # move suppression: lam sum_s |u(s) - u(s-1)|^2, u(-1) the last command
        MtW = self._Mt * (beta * self.window)[None, :]  # (Hu, Hp)
        H_axis = self._tracking_hessian(alpha, beta, lam)  # (Hu, Hu)
        f = 2.0 * alpha * (MtW @ cvec)  # (Hu, 3)
        if self.moving is None:
            if self._DtD is not None:
                f[0] -= 2.0 * lam * self._last_cmd
            return beta, H_axis, f
        # a moving reference: the input and its changes are weighed relative to the slot's
        # own motion (Vf, m/s), gamma |U - Vf|^2 + lam |D (U - Vf)|^2, so that flying with
        # the formation costs nothing and a plan that comes to rest with its reference is
        # not charged for it (docs/controller/moving.md)
        Vf = self._slot_velocity  # (Hu, 3)
        f -= 2.0 * c.gamma * Vf
        if self._DtD is not None:
            f -= 2.0 * lam * (self._DtD @ Vf)
            f[0] -= 2.0 * lam * (self._last_cmd - self._slot_velocity_before)
        return beta, H_axis, f

    def _avoidance_term(self, k, x, base, nbrs, futures, own, own_shifted, U0, err) -> _AvoidanceTerm:
        """Collision avoidance with the neighbours (all heard, or the graph's) and the posts:
        the thesis's repulsive field (its gradient on x, y and its rank-one curvatures) and
        rows, or the planes' rows. ``kept_why`` is set when no plan may be drawn this tick."""
        av = self.settings.avoidance
        Hp, Hu, M = self.Hp, self.Hu, self.M
        grad = None
        quad_terms: list[tuple[float, np.ndarray]] = []  # (coef, g (Hu, 3)) -> coef * g g'
        avoid_idx = [i for i, nb in enumerate(nbrs) if av.avoid == "heard" or nb.consensus]
        dropped = 0
        if len(avoid_idx) > self._k and not av.planes:  # the planes fill their slots step by step
            dist = [np.linalg.norm(futures[i][0, :2] - x[:2]) for i in avoid_idx]
            order = np.argsort(dist)
            dropped = len(avoid_idx) - self._k
            avoid_idx = [avoid_idx[j] for j in order[: self._k]]
        if av.mode == "none":
            return _AvoidanceTerm(grad, quad_terms, dropped)
        targets = [futures[i][1:, :2] for i in avoid_idx]
        safe = [av.D + av.margin + nbrs[i].clearance_m for i in avoid_idx]
        slot = list(range(len(avoid_idx)))
        for o_i, ob in enumerate(self.obstacles):
            targets.append(np.repeat(np.asarray(ob.center_xy_m, float)[None, :], Hp, axis=0))
            safe.append(av.D + av.margin + ob.radius_m)
            slot.append(self._k + o_i)
        if av.planes:  # every row rewritten, none where no target is in reach
            dropped = self._fill_plane_rows(k, x, base, nbrs, futures, avoid_idx, own_shifted)
            if self._blocked:
                return _AvoidanceTerm(grad, quad_terms, dropped,
                                      kept_why=f"plan in force kept: {', '.join(self._blocked)} may fly a plan "
                                               "not heard of, which the shifted plan alone keeps clear of")
        rows = av.hard and not av.planes
        if targets and ((av.soft and av.k_d > 0) or rows):  # the thesis's field and rows, linearised at own
            Ot = np.stack(targets)  # (J, Hp, 2)
            Ds = np.asarray(safe)  # (J,)
            a = own[None, :, _XY] - Ot  # (J, Hp, 2)
            h2 = (a * a).sum(axis=(1, 2)) / Hp
            Mta = self._Mt @ a  # (J, Hu, 2): M' a per target
            if av.soft and av.k_d > 0:
                pen = avoidance_penalty(M, a, Ds, av.k_d, av.gain_eps, av.gain_cap, Mta)
                if av.swirl_deg and err > SWIRL_ERROR_IN_D * av.D:
                    # while still far from its reference, turn the repulsion of the targets
                    # within reach; a formation that is reached is left untouched
                    turn = np.linalg.norm(x[None, :2] - Ot[:, 0], axis=1) < Ds + 2.0 * self._reach_m
                    g_j = -pen.gain[:, None, None] * pen.Mta  # (J, Hu, 2) per-target gradients
                    grad = g_j[~turn].sum(axis=0) + g_j[turn].sum(axis=0) @ self._swirl.T
                else:
                    grad = pen.grad
                if av.quadratic:
                    for j in range(len(targets)):
                        g = np.zeros((Hu, 3))
                        g[:, _XY] = pen.Mta[j]
                        quad_terms.append((float(pen.rank_one[j]), g))
            if rows:
                # Rows only for targets that can come within D during the horizon: beyond
                # reach (both at full speed, towards each other) a row can never bind.
                reach = Ds + self._reach_m + np.where(np.asarray(slot) < self._k, self._reach_m, 0.0)
                near = np.linalg.norm(x[None, :2] - Ot[:, 0], axis=1) < reach
                idx = np.flatnonzero(near)
                self._fill_avoidance_rows(a[idx], Mta[idx], h2[idx], Ds[idx], own, Ot[idx], U0, [slot[j] for j in idx])
        elif rows and self._n_av:
            self._clear_rows(self._row_av, self._n_av)
        return _AvoidanceTerm(grad, quad_terms, dropped)

    def _connectivity_term(self, futures, cons, own, U0, quad_terms: list) -> np.ndarray | None:
        """Connectivity with the graph neighbours (3D): the field's gradient (Hu, 3) (None
        without one); its rank-one curvatures are appended to ``quad_terms``, its rows written."""
        cn, Hp = self.settings.connectivity, self.Hp
        if cn.mode == "none":
            return None
        cn_idx = cons[: self.max_neighbors]
        if not cn_idx:
            if cn.hard:
                self._clear_rows(self._row_cn, self._n_cn)
            return None
        grad = None
        Xj = futures[np.asarray(cn_idx, dtype=np.int64), 1:]  # (J, Hp, 3)
        a = own[None] - Xj
        h2 = (a * a).sum(axis=(1, 2)) / Hp
        Mta = self._Mt @ a  # (J, Hu, 3)
        if cn.soft and cn.k_c > 0:
            pen = connectivity_penalty(self.M, a, cn.E, cn.k_c, cn.gain_eps, cn.gain_cap, Mta)
            grad = pen.grad
            for j in range(len(cn_idx) if cn.quadratic else 0):
                if pen.rank_one[j] > 0:
                    quad_terms.append((float(pen.rank_one[j]), pen.Mta[j]))
        if cn.hard:
            self._fill_connectivity_rows(Mta, h2, U0)
        return grad

    def _workspace_bounds(self, base: np.ndarray) -> None:
        """The workspace rows: constant, their bounds move with the free response."""
        if not self._ws_rows:
            return
        b_ws = np.broadcast_to(base, (self.Hp, 3))[self._ws_t, self._ws_axis]  # (R,) the free response at each row
        r0, r1 = self._row_ws, self._row_ws + len(self._ws_rows)
        bound = (self._ws_limit - b_ws) * self._ws_scale
        self._l[r0:r1] = np.where(self._ws_lower, bound, -np.inf)
        self._u[r0:r1] = np.where(self._ws_lower, np.inf, bound)

    def _objective(self, H_axis: np.ndarray, quad_terms: list, f: np.ndarray) -> bool:
        """P's values and q, normalised; True when P changed (the solver must take it)."""
        Hu = self.Hu
        iu, ju = self._P_idx
        # Normalise the objective so its Hessian has unit mean diagonal: OSQP converges
        # better, and the slack weight is then relative to the cost's own scale.
        scale = Hu / max(self._H_trace, 1e-12)
        self._scale = scale
        if quad_terms:
            H = np.kron(H_axis, np.eye(3))
            # Each rank-one term is capped at QUAD_CAP times the tracking Hessian's mean
            # diagonal: near D or E its coefficient diverges and would wreck OSQP's conditioning.
            limit = QUAD_CAP * float(np.trace(H_axis)) / Hu
            Gq = np.stack([g.ravel() for _c, g in quad_terms])  # (Q, 3 Hu)
            g2 = (Gq * Gq).sum(axis=1)
            coef = np.where(g2 > 0, np.minimum([c_ for c_, _g in quad_terms], limit / np.where(g2 > 0, g2, 1.0)), 0.0)
            H += Gq.T @ (coef[:, None] * Gq)
            update_P = self._store_P_vals(H[iu, ju] * scale)
            self._P_key = None
        elif self._P_key != self._H_key or not self._qp.is_set_up:  # the tracking Hessian alone: new weights
            update_P = self._store_P_vals(H_axis[self._P_si, self._P_sj] * self._P_same * scale)
            self._P_key = self._H_key
        else:
            update_P = False
        self._q[: self.nU] = f.ravel() * scale
        return update_P

    def _input_bounds(self, s0: np.ndarray | None, shifted: np.ndarray) -> None:
        """The rate rows (u within a_max T of the last command), the rest rows (the lag
        model's velocity and its filter at rest at the horizon's end) and the trust region
        around the shifted plan."""
        c, Hu = self.settings.controller, self.Hu
        if self._rate:  # u(k) within a_max T of the last command, every change after it too
            a_now = c.a_max if c.a_max > 0 else (c.vehicle_a_max * self.a_scale if self._model_lags else math.inf)  # m/s^2
            step = np.full(3, a_now * c.T)  # (3,) m/s per tick, per axis (inf: no bound this tick)
            if self.settings.avoidance.planes:  # widened where the plan could not come to rest in time
                step = np.maximum(step, np.abs(self._last_cmd) / (Hu - 1) + 1e-9)
            self._l[:3] = np.maximum(self._u_min[:3], self._last_cmd - step)
            self._u[:3] = np.minimum(self._u_max[:3], self._last_cmd + step)
            r0 = self._row_rate
            steps = self._rate_steps  # (Hu - 1, 3), each row the bound: the rows' order, step-major
            steps[:] = step
            self._l[r0 : r0 + self._n_rate] = -steps.ravel()
            self._u[r0 : r0 + self._n_rate] = steps.ravel()
        if self._n_rest:  # v(k+Hu-1) = 0 and w(k+Hu-1) = 0: the inputs cancel the free response
            r0 = self._row_rest
            free = np.concatenate([self._pred.G[Hu - 1] @ s0, self._pred.Gw[Hu - 1] @ s0])[: self._n_rest]  # (n_rest,) m/s
            self._l[r0 : r0 + self._n_rest] = np.where(self._rest_on, -free, -np.inf)
            self._u[r0 : r0 + self._n_rest] = np.where(self._rest_on, -free, np.inf)
        if self._n_tr:  # the trust region around the shifted plan, where it is tighter than any plan's reach
            r0 = self._row_tr
            centre = ((self.M @ shifted[:, _XY]) / self._M_norm[:, None]).ravel()  # (2 Hp,) scaled: step-major, x then y
            half = np.repeat(np.where(self._dev_m > self._rho_m, self._rho_m / self._M_norm, np.inf), 2)
            self._l[r0 : r0 + self._n_tr] = centre - half
            self._u[r0 : r0 + self._n_tr] = centre + half

    def _solve(self, shifted: np.ndarray, update_P: bool):
        """Solve from the shifted plan; where the model has just changed, once more without
        the rest rows and with the rate bounds of the shifted plan (see below)."""
        s, Hu = self.settings, self.Hu
        x0 = np.concatenate([shifted.ravel(), np.zeros(self.n_slack)])
        if self._n_av and s.avoidance.planes:  # the shifted plan with the slacks it needs: a feasible start
            x0[self._col_av : self._col_av + self._n_av_slack] = self._u[self._col_av : self._col_av + self._n_av_slack]
        sol = self._qp.solve(self._P_vals, self._q, self._A_vals, self._l, self._u, x0, update_P=update_P)
        if sol.x is None and s.avoidance.planes and (self._n_rest or self._rate):
            # The shifted plan meets every row but two kinds when the model has just changed:
            # the new model's rest rows (the old plan comes to rest under the old model), and
            # rate bounds that shrank with the last command. Solved again without the rest rows
            # and with the rate bounds widened to the shifted plan's own changes, the QP is
            # feasible (the shifted plan is a point of it) and the planes still hold in full
            # (docs/safety.md, "Recursive feasibility"): better than the published plan's
            # fallback, which the next ticks could not leave either.
            if self._n_rest:
                r0 = self._row_rest
                self._l[r0 : r0 + self._n_rest] = -np.inf
                self._u[r0 : r0 + self._n_rest] = np.inf
            if self._rate:
                moves = np.abs(np.diff(np.vstack([self._last_cmd[None, :], shifted]), axis=0)).max(axis=0) + 1e-9  # (3,)
                r0 = self._row_rate
                wide = np.maximum(self._u[r0 : r0 + 3], moves)
                self._l[:3] = np.maximum(self._u_min[:3], np.minimum(self._l[:3], self._last_cmd - moves))
                self._u[:3] = np.minimum(self._u_max[:3], np.maximum(self._u[:3], self._last_cmd + moves))
                self._l[r0 : r0 + self._n_rate] = -np.tile(wide, Hu - 1)
                self._u[r0 : r0 + self._n_rate] = np.tile(wide, Hu - 1)
            again = self._qp.solve(self._P_vals, self._q, self._A_vals, self._l, self._u, x0, update_P=False)
            if again.x is not None:
                sol, self._relaxed_rows = again, True
        return sol

    def _watch_deadlock(self, k: int, x: np.ndarray, err: float, sol) -> None:
        """Progress: the error fell by 5 % (or 1 cm) below its best. None for deadlock_s
        while a plane binds the plan's first step: take the sub-goal D + 2 buffer to the
        right of that plane (we pass the agent or post that holds us on its left) until
        the error falls below its best, the sub-goal is reached, or 3 deadlock_s pass;
        then deadlock_s more to make progress before the next one. Private to this agent:
        the planes, and so safety, are untouched."""
        av = self.settings.avoidance
        window = max(1, int(round(av.deadlock_s / self.T)))
        if not math.isfinite(self._best_err):  # the first tick (or after a reset): the error to beat
            self._best_err, self._best_k = err, k
            return
        # done: at the slot as far as the others can tell (within the buffer); with a moving
        # reference, anywhere within D of the slot, since a lag behind a slot that moves is
        # tracking, not a stall, and a sub-goal (a point at rest) would leave the moving frame
        done_m = av.D if self.moving is not None else max(av.buffer_m, 0.01)
        if err < self._best_err - max(0.01, 0.05 * self._best_err) or err <= done_m:
            # progress, or done
            self._best_err, self._best_k = err, k
            self._escape_until = None  # back to the formation
            return
        if self._escape_until is not None:
            reached = float(np.linalg.norm((x - self._escape_goal)[:2])) <= ESCAPE_DONE * (av.D + 2.0 * av.buffer_m)
            if k < self._escape_until and not reached:
                return  # an escape holds its sub-goal: one that turned with every plane would swing
            # the escape is over: a full window to make progress from here before the next
            self._escape_until, self._best_k = None, k
            return
        # within D of its slot an agent waits as long as a sub-goal may last before it takes
        # one: there a stop is mostly a neighbour settling, and an excursion of 2 (D + 2
        # buffer) costs more than the wait (docs/safety.md, "Deadlocks")
        if sol.x is None or k - self._best_k < (ESCAPE_HOLD * window if err <= av.D else window):
            return
        held = self._binding_normal(sol.x)
        if held is None:
            return  # nothing holds us: no deadlock
        binding, who = held
        # go round the agent or post that holds us, keeping it on our left, until the error falls
        right = np.array([-binding[1], binding[0], 0.0])  # heading -n: its right is (-n_y, n_x)
        reach = ESCAPE_REACH * (av.D + 2.0 * av.buffer_m)
        goal = x + reach * right
        if who is not None and self._post_in_the_way(x, goal):
            # an agent in a gate: no room on the right. The two of a pair know each other's
            # id, so one of them (the smaller id) backs away along the plane's normal and the
            # other keeps its way: a strict order, so some agent always goes on
            if self.id > who:
                return
            goal = x + reach * np.array([binding[0], binding[1], 0.0])
        ws = self.settings.workspace
        if ws.bounded:  # never a sub-goal outside the room: it would press the vehicle into a wall
            lo, hi = np.asarray(ws.min_m, float) + 0.5 * av.D, np.asarray(ws.max_m, float) - 0.5 * av.D
            goal = np.where(lo <= hi, np.clip(goal, lo, hi), goal)
        self._escape_goal = goal
        self._escape_until = k + ESCAPE_HOLD * window
        self.escapes += 1

    def _post_keep_m(self) -> np.ndarray:
        """(P,) m: how far from each post's centre the post rows keep this agent's plan."""
        av = self.settings.avoidance
        # a post takes no share of a stray: a vehicle whose model lags keeps a second buffer
        # against it (docs/safety.md, condition 4)
        post_extra_m = av.buffer_m if self._model_lags else 0.0
        D = av.D + av.margin
        return self._post_r + D + av.buffer_m + post_extra_m + self._chord_post_m + self.tracking_error_m

    def _post_in_the_way(self, x: np.ndarray, goal: np.ndarray) -> bool:
        """A post keeps the straight way from x to goal (3,) m, world ENU, from clearing it by D + buffer."""
        if not self.obstacles:
            return False
        av = self.settings.avoidance
        c = np.array([ob.center_xy_m for ob in self.obstacles], float)  # (J, 2)
        r = np.array([ob.radius_m for ob in self.obstacles], float)  # (J,)
        return bool((closest_on_segments(x[None, :2] - c, goal[None, :2] - c) < r + av.D + av.buffer_m).any())

    def _binding_normal(self, xsol: np.ndarray) -> tuple[np.ndarray, str | None] | None:
        """The normal (2,) of the plane row at the first predicted steps that the solution
        holds tightest (within 2 cm) and the id of the neighbour behind it (None: a post),
        or None when no plane binds."""
        if not self._n_av:
            return None
        Hu, Hp = self.Hu, self.Hp
        vals = self._A_vals[self._A_av].reshape(self._n_targets, Hp, 2 * Hu + 1)
        lo = self._l[self._row_av : self._row_av + self._n_av].reshape(self._n_targets, Hp)
        U = xsol[: self.nU].reshape(Hu, 3)[:, _XY].ravel()
        steps = slice(0, min(3, Hp))
        g = vals[:, steps, : 2 * Hu]
        res = np.where(np.isfinite(lo[:, steps]), g @ U - lo[:, steps], np.inf)
        j, t = np.unravel_index(int(np.argmin(res)), res.shape)
        if not res[j, t] < 0.02 / max(float(np.linalg.norm(self.M[t])), 1e-9):  # rows are scaled by 1/|M_t|
            return None
        gv = g[j, t].reshape(Hu, 2)
        n = gv[0] if np.linalg.norm(gv[0]) > 0 else gv.sum(axis=0)
        nb = int(self._slot_nbr[j, t]) if j < self._k else -1  # (only the planes watch for deadlocks)
        who = self._slot_ids[nb] if nb >= 0 else None
        return n / max(float(np.linalg.norm(n)), 1e-12), who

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

    def _fill_plane_rows(self, k: int, x: np.ndarray, base: np.ndarray, nbrs: list[_Neighbor], futures: list[np.ndarray],
                         avoid_idx: list[int], own_shifted: np.ndarray) -> int:
        """Separating half-planes at every predicted step (docs/safety.md), written in place;
        returns how many (neighbour, step) pairs in reach found no slot (0 unless K is too few).

        Pair (i, j) at step t: the plane through the midpoint m_t of the two agents'
        previous plans P_i(t), P_j(t) as both published them, normal n_t along P_i - P_j
        turned counter-clockwise by the right-hand angle where the pair has room for it.
        Each agent keeps its own side with half-width w = D/2 + buffer + chord:
            n_t'(x + M_t U) >= n_t' m_t + w_t.
        The two agents draw the same plane from the same published data, so when both
        hold their rows the pair keeps 2 w >= D apart. A post: the plane tangent to the
        circle of radius R + D + buffer + chord around it (a second buffer once the model
        has a lag: a post takes no share of a stray), at the point nearest P_i(t).
        Step t's K neighbour slots take the neighbours in reach there, nearest first: those
        whose plans come within 2 w + 2 sqrt(2) min(rho, dev_t) (_plan_slots); a pair
        farther apart cannot meet at that step.
        Where the agent's own shifted plan keeps less than w_t (a pair that starts too
        close, a vehicle that strays from its plan), the row's slack may give up that
        shortfall and no more, at the exact L1 penalty: the shifted plan is always
        feasible, so is the QP, a pair is never pushed closer than the shifted plan keeps,
        and the penalty takes back every bit of width that some plan can take back (the
        width given up is reported as relaxed_m). Lowering w_t itself to the shortfall
        instead would let the plan settle on the lowered plane, and a vehicle that strays
        the same way every tick would ratchet the pair together.
        """
        Hp, Hu = self.Hp, self.Hu
        K = self._k
        pub = self._pub
        # this agent's plan in force as the neighbours hold it: published at pub[0] and told
        # again at every tick since (a daemon publishes the plan in force, kept, for a tick
        # that made none; the batch simulator plans at every tick)
        mine = None
        if pub is not None and k > pub[0]:  # its path from step gone on, the last input held past its end
            gone_pub = k - pub[0]
            g = min(gone_pub, Hp)
            path = pub[3][:, _XY]  # (Hp, 2): the published positions at steps 1..Hp
            held = self._held_steps[:g] + float(gone_pub - g)  # steps past the path's end
            mine = np.concatenate([path[g:], path[-1] + self.T * pub[2][-1, _XY] * held])
        still = np.empty((Hp, 2))
        still[:] = x[_XY]
        dev = np.sqrt(2.0) * np.minimum(self._rho_m, self._dev_m)  # (Hp,) m: how far one agent's plan can move at step t
        n_tg = self._n_targets
        N_all = np.zeros((n_tg, Hp, 2))  # the rows' normals, offsets, half-widths; unused rows stay off
        O_all = np.zeros((n_tg, Hp, 2))
        W_all = np.zeros((n_tg, Hp))
        on = np.zeros((n_tg, Hp), bool)
        dropped = 0
        unk_rows = None  # (n_tg, Hp): rows against a neighbour whose plan in force is not known, if any
        self._blocked = []
        if self._slot_nbr is None or self._slot_nbr.shape != (K, Hp):
            self._slot_nbr = np.empty((K, Hp), dtype=np.int64)
        self._slot_nbr.fill(-1)  # the neighbour (index into self._slot_ids) in slot s at step t
        self._slot_ids = [nbrs[i].id for i in avoid_idx]
        J = len(avoid_idx)
        known = np.array([nbrs[i].known for i in avoid_idx], bool)  # (J,) the plan in force heard of
        any_unknown = not known.all()
        if self.compiled_rows and not any_unknown:
            return self._compiled_plane_rows(base, nbrs, avoid_idx, futures, own_shifted, mine, still, dev)
        if J and K:
            Pj, Pi, w = self._pair_sides(nbrs, avoid_idx, futures, mine, still)
            d = Pi - Pj
            dist = np.sqrt((d * d).sum(axis=2))  # (J, Hp)
            reach = 2.0 * w[:, None] + 2.0 * dev[None, :]  # (J, Hp)
            if any_unknown:
                unknown = ~known  # (J,)
                # what it may fly since its last plan heard: any input in the box, from the
                # tick after that plan's (from its position, without a plan), so at step t it
                # is within r_t per axis of that plan's rollout (docs/safety.md, "Ticks that
                # miss their deadline"); this agent keeps the whole 2 w beyond that box
                ages = np.array([nbrs[i].age_ticks for i in avoid_idx], dtype=float)
                # (J,) ticks it may have flown unheard of before step 1: since its plan's first input, or since its position
                unheard = np.where(np.array([nbrs[i].plan_u_m_s is not None for i in avoid_idx]), ages - 1.0, ages)
                # (J, Hp) m per axis; _dev_m[t] is T (t + 1) du, the same box from step 1 on
                box = np.where(unknown[:, None], self._dev_m[None, :] + self.T * self._du_m_s * unheard[:, None], 0.0)
                reach = np.where(unknown[:, None], 2.0 * w[:, None] + np.sqrt(2.0) * box + dev[None, :], reach)
            key = np.where(dist <= reach, dist, np.inf)  # in reach at step t
            order = np.argsort(key, axis=0, kind="stable")[:K]  # (K', Hp) nearest first, per step
            k_used = order.shape[0]
            sel = (order, self._steps_row)
            taken = np.isfinite(key[sel])  # (K', Hp)
            dropped = 0 if k_used == J else int(np.isfinite(key).sum() - taken.sum())  # every one has a slot when K >= J
            coincident = np.zeros((J, 1, 2))
            coincident[:, 0, 0] = self._ties(nbrs, avoid_idx)
            n = np.where(dist[:, :, None] > 1e-9, d / np.maximum(dist, 1e-9)[:, :, None], coincident)
            N = self._right_hand(n, dist, 2.0 * w[:, None])
            if any_unknown:  # the plane at the box's far side, not the pair's shared one
                u3 = unknown[:, None, None]
                N = np.where(u3, n, N)
                O_all[:k_used] = np.where(u3, Pj, self._plane_origins(Pi, Pj, N, avoid_idx, nbrs))[sel]
                W_all[:k_used] = np.where(unknown[:, None], 2.0 * w[:, None] + np.abs(n).sum(axis=2) * box, w[:, None])[sel]
                unk_rows = np.zeros((n_tg, Hp), bool)
                unk_rows[:k_used] = unknown[order] & taken
            else:
                O_all[:k_used] = self._plane_origins(Pi, Pj, N, avoid_idx, nbrs)[sel]
                W_all[:k_used] = w[order]
            N_all[:k_used] = N[sel]
            on[:k_used] = taken
            self._slot_nbr[:k_used] = np.where(taken, order, -1)
        if self.obstacles:
            c = self._post_xy  # (P, 2)
            Pi = mine if mine is not None else still  # (Hp, 2)
            w = self._post_keep_m()  # (P,)
            d = Pi[None] - c[:, None, :]  # (P, Hp, 2)
            dist = np.sqrt((d * d).sum(axis=2))
            n = np.where(dist[:, :, None] > 1e-9, d / np.maximum(dist, 1e-9)[:, :, None], np.array([1.0, 0.0]))
            N_all[K:] = self._right_hand(n, dist, w[:, None])
            O_all[K:] = c[:, None, :]
            W_all[K:] = w[:, None]
            on[K:] = dist <= w[:, None] + dev[None, :]
        vals = self._A_vals[self._A_av].reshape(n_tg, Hp, 2 * Hu + 1)  # a view: written in place
        r0 = self._row_av
        N_all *= on[:, :, None]  # rows out of reach: no gradient, no bound
        kept = (N_all * (own_shifted[None, :, _XY] - O_all)).sum(axis=2)  # (J, Hp) what the shifted plan keeps
        if unk_rows is not None and unk_rows.any():
            # A row against an unknown plan is hard, or no plan is drawn: the shifted plan is
            # safe against whatever the neighbour flies (it drew its own planes against it),
            # a new plan only where it keeps clear of all of that. Where the shifted plan does
            # not, the plan in force flies on (step() returns it, KEPT).
            short = unk_rows & (kept < W_all - 1e-9)
            if short.any():
                slots = np.flatnonzero(short.any(axis=1))
                idx = {int(self._slot_nbr[s_, t]) for s_ in slots for t in np.flatnonzero(short[s_])}
                self._blocked = sorted(self._slot_ids[i] for i in idx if i >= 0)
        # the width asked for: w, or (far inside it) what one tick at full speed can add to
        # what the shifted plan keeps; the slack may give up the shortfall below that
        W_ask = np.minimum(W_all, np.maximum(kept, 0.0) + self._restore_m)  # = W wherever kept >= W
        inv = 1.0 / self._M_norm  # (Hp,) rows scaled to a unit gradient
        short_scaled = np.maximum(0.0, W_ask - kept) * on * inv  # (J, Hp) at most restore_m (beyond w - kept), scaled
        lo = (N_all * (O_all - base[None, :, _XY])).sum(axis=2) + W_ask  # (J, Hp); base (Hp, 3) or (1, 3)
        vals[:, :, : 2 * Hu] = (self._M_unit[None, :, :, None] * N_all[:, :, None, :]).reshape(n_tg, Hp, 2 * Hu)
        self._l[r0 : r0 + self._n_av] = np.where(on, lo * inv, -np.inf).ravel()
        self._u[r0 : r0 + self._n_av] = np.inf
        self._plane_short_scaled[:] = short_scaled.ravel()
        self._plane_below_m[:] = ((W_all - W_ask) * on).ravel()
        # One slack s_j in [0, S_j] per slot, S_j its largest shortfall, entering row t with
        # coefficient short_t / S_j: a row gives up at most its own shortfall, rows without
        # one are hard, the shifted plan (s_j = S_j) stays feasible (so does the QP), and no
        # plan comes closer than the shifted plan keeps (no ratchet). Its cost
        # W sum_t short_t / S_j per unit is exact whenever W exceeds every row's multiplier,
        # as with one slack per row (sum_t lambda_t short_t / S_j <= max lambda sum_t short_t / S_j).
        S = short_scaled.max(axis=1)  # (J,) scaled row units
        has = S > 0.0
        coef = np.where(has[:, None], short_scaled / np.where(has, S, 1.0)[:, None], 0.0)
        vals[:, :, 2 * Hu] = coef
        c0 = self._col_av
        self._u[c0 : c0 + self._n_av_slack] = S
        self._q[c0 : c0 + self._n_av_slack] = PLANE_SLACK_WEIGHT * coef.sum(axis=1)
        return dropped

    def _compiled_plane_rows(self, base: np.ndarray, nbrs: list[_Neighbor], avoid_idx: list[int], futures: np.ndarray,
                             own_shifted: np.ndarray, mine: np.ndarray | None, still: np.ndarray, dev: np.ndarray) -> int:
        """:meth:`_fill_plane_rows` where every neighbour's plan in force is known, in C
        (agentd/control/_planes.c): the same operations in the same order, so the same rows
        bitwise (tests/test_planes_kernel.py); the numpy code is the reference."""
        Hp, Hu, K = self.Hp, self.Hu, self._k
        pairs = avoid_idx if K else []  # no slot: no neighbour rows
        J = len(pairs)
        Pj, Pi, w = self._pair_sides(nbrs, pairs, futures, mine, still)
        sharing = self._shares_room()
        same = self._same_path(nbrs, pairs) if sharing else np.zeros(J)
        dirs = self._path_dirs if sharing else np.zeros((Hp, 2))
        post_w = self._post_keep_m() if self.obstacles else np.zeros(0)
        r0, c0, n_av, n_sl = self._row_av, self._col_av, self._n_av, self._n_av_slack
        return _planes.fill(
            J, K, len(self.obstacles), Hp, Hu, Pi, Pj, w, self._ties(nbrs, pairs), same, dirs, self._post_xy,
            mine if mine is not None else still, post_w, dev, np.ascontiguousarray(own_shifted[:, _XY]),
            np.ascontiguousarray(np.broadcast_to(base[:, _XY], (Hp, 2))), self._M_unit, self._M_norm,
            self._rh_cos, self._rh_sin, PLANE_SHARE_MOVING, 2.0 * self._w0_m, float(self._restore_m), PLANE_SLACK_WEIGHT,
            self._A_vals[self._A_av], self._l[r0 : r0 + n_av], self._u[r0 : r0 + n_av], self._plane_short_scaled,
            self._plane_below_m, self._slot_nbr, self._u[c0 : c0 + n_sl], self._q[c0 : c0 + n_sl])

    def _plane_origins(self, Pi: np.ndarray, Pj: np.ndarray, N: np.ndarray, avoid_idx: list[int],
                       nbrs: list[_Neighbor]) -> np.ndarray:
        """(J, Hp, 2): a point of each pair's plane at each step. The midpoint of the two
        plans; a formation whose reference moves shares the pair's spare room (the width
        beyond 2 w0 along the normal) by that motion: the agent behind takes
        PLANE_SHARE_MOVING of it from the agent ahead, so that a column is not held to
        (gap / 2 - w) / T (docs/controller/moving.md). Both agents draw the same plane: the
        same published plans, the same path (``path_seq``), w0 the mission's."""
        mid = 0.5 * (Pi + Pj)
        if not self._shares_room():
            return mid
        same = self._same_path(nbrs, avoid_idx)
        room = np.maximum(0.0, (N * (Pi - Pj)).sum(axis=2) - 2.0 * self._w0_m)  # (J, Hp) m
        share = -PLANE_SHARE_MOVING * (N * self._path_dirs[None]).sum(axis=2) * room * same[:, None]  # (J, Hp) m
        return mid - share[:, :, None] * N

    def _pair_sides(self, nbrs: list[_Neighbor], avoid_idx: list[int], futures: np.ndarray, mine: np.ndarray | None,
                    still: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Pj, Pi, w) for the pairs with the neighbours ``avoid_idx``: their plans' positions
        at steps 1..Hp (J, Hp, 2) m, world ENU; this agent's side of each pair (J, Hp, 2) m:
        its plan in force where both have a plan (the planes between the plans), else where
        it is (a buffered Voronoi cell, held over the horizon); and each pair's half-width
        w (J,) m. ``mine``: this agent's plan in force (Hp, 2) m or None; ``still``: (Hp, 2) m."""
        Pj = futures[np.asarray(avoid_idx, dtype=np.int64), 1:, _XY]
        with_plan = np.array([nbrs[i].plan_u_m_s is not None for i in avoid_idx], bool) & (mine is not None)
        Pi = np.where(with_plan[:, None, None], mine if mine is not None else still, still[None])
        w = self._w0_m + np.array([nbrs[i].clearance_m for i in avoid_idx], float) + self.tracking_error_m
        return Pj, Pi, w

    def _ties(self, nbrs: list[_Neighbor], avoid_idx: list[int]) -> np.ndarray:
        """(J,): the side (+1 or -1 along x) of each pair whose plans coincide, by id."""
        return np.array([1.0 if self.id > nbrs[i].id else -1.0 for i in avoid_idx])

    def _shares_room(self) -> bool:
        """A moving formation's reference moves within the horizon: its pairs share the spare room."""
        return self.moving is not None and bool(self._path_dirs.any())

    def _same_path(self, nbrs: list[_Neighbor], avoid_idx: list[int]) -> np.ndarray:
        """(J,) 1.0 where the pair shares the moving formation's spare room: peers on the same
        path; a leader and its follower (one listens to the other, not back) keep the
        midpoint: the follower behind takes no room from its leader, whose reference it
        follows, and a leader behind none from its follower."""
        return np.array([nbrs[i].path_seq == self.path_seq and nbrs[i].id not in self.one_way for i in avoid_idx], float)

    def _right_hand(self, n: np.ndarray, dist: np.ndarray, need: float) -> np.ndarray:
        """Normals (..., 2) turned counter-clockwise by the right-hand angle, or by less
        where the pair is too close for it: the turned plane must still leave the shifted
        plans their distance ``need`` (cos(angle) dist >= need). Both agents of a pair turn
        their opposite normals alike, so they still draw one plane."""
        if self._rh_sin == 0.0:
            return n
        cos = np.maximum(self._rh_cos, np.minimum(1.0, need / np.maximum(dist, 1e-9)))
        sin = np.sqrt(np.maximum(0.0, 1.0 - cos * cos))
        out = np.empty(n.shape)
        nx, ny = n[..., 0], n[..., 1]
        out[..., 0] = cos * nx - sin * ny
        out[..., 1] = sin * nx + cos * ny
        return out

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

    def _store_P_vals(self, P_U: np.ndarray) -> bool:
        """Keep P's new values of the U block (the slacks' are constant); True when the
        solver must be given them (changed, or not set up yet)."""
        if self._qp.is_set_up and np.array_equal(P_U, self._P_vals[self._P_slice]):
            return False
        P_all = np.empty(self._P_pattern.nnz)
        P_all[self._P_slice] = P_U
        P_all[self._P_slack] = SLACK_QUADRATIC
        self._P_vals = P_all
        return True

    def _neighbor_futures(self, nbrs: list[_Neighbor], distributed: bool) -> np.ndarray:
        """Each neighbour's positions at k, ..., k+Hp: (J, Hp+1, 3).

        Distributed: rolled out from its plan (the whole shifted plan, or its first input
        held); otherwise, or without a plan, static at its last reported position. Plans of
        one length and age (the usual case) are rolled out together, exactly as
        :func:`rollout_plan` does one at a time.
        """
        Hp, T = self.Hp, self.T
        constant = self.settings.controller.neighbor_prediction == "constant_input"
        out = np.empty((len(nbrs), Hp + 1, 3))
        groups: dict[tuple[int, int], list[int]] = {}
        for i, nb in enumerate(nbrs):
            if distributed and nb.plan_u_m_s is not None:
                L = 1 if constant else nb.plan_u_m_s.shape[0]
                groups.setdefault((L, nb.age_ticks), []).append(i)
            else:
                out[i] = nb.position_m
        for (L, age), members in groups.items():
            plans = np.array([nbrs[i].plan_u_m_s[:L] for i in members])  # (G, L, 3)
            if not math.isfinite(plans.sum()):  # validated here, stacked (cheaper than one by one)
                bad = next(nbrs[i].id for i in members if not np.isfinite(nbrs[i].plan_u_m_s).all())
                raise InvalidState(f"neighbour {bad} plan_u_m_s must be finite")
            key = (L, age)
            ix = self._roll_idx.get(key)
            if ix is None:  # inputs at k .. k+Hp-1, and those flown from k - age to k
                ix = self._roll_idx[key] = (np.minimum(np.arange(age, age + Hp), L - 1), np.minimum(np.arange(age), L - 1))
            idx, idx_flown = ix
            # from the reported position at k - age, along the inputs flown since: where it is at k
            flown = plans[:, idx_flown].sum(axis=1) if age else 0.0  # (G, 3)
            pos = self._nbr_pos[members] if self._nbr_pos is not None else np.stack([nbrs[i].position_m for i in members])
            start = pos + T * flown  # (G, 3)
            out[members, 0] = start
            out[members, 1:] = start[:, None, :] + T * np.cumsum(plans[:, idx], axis=1)
        return out

    # ------------------------------------------------------------------ checks
    def _check_neighbors(self, neighbors: Sequence[NeighborInfo]) -> list[_Neighbor]:
        """The neighbours validated all at once (shapes, finite values; the plans' values are
        checked where they are stacked, in _neighbor_futures); the one-by-one check names
        the culprit when the batch fails."""
        n = len(neighbors)
        self._nbr_pos = None
        if not n:
            return []
        try:
            pos = np.array([nb.position_m for nb in neighbors], dtype=float)
            off = np.array([nb.offset_m for nb in neighbors], dtype=float)
            aux = np.array([(nb.age_ticks, nb.clearance_m) for nb in neighbors], dtype=float)  # (J, 2)
            plans = [None if nb.plan_u_m_s is None else np.asarray(nb.plan_u_m_s, dtype=float) for nb in neighbors]
        except (TypeError, ValueError):
            return [self._check_neighbor(nb) for nb in neighbors]
        ok = (pos.shape == (n, 3) and off.shape == (n, 3) and math.isfinite(pos.sum() + off.sum() + aux.sum())
              and bool((aux >= 0.0).all()) and all(p is None or (p.ndim == 2 and p.shape[1] == 3 and p.shape[0] >= 1) for p in plans))
        if not ok:
            return [self._check_neighbor(nb) for nb in neighbors]
        ages = aux[:, 0].astype(int).tolist()
        clears = aux[:, 1].tolist()
        self._nbr_pos = pos  # (J, 3), for the rollouts (_neighbor_futures)
        return [_Neighbor(nb.id, pos[j], off[j], plans[j], ages[j], bool(nb.consensus), clears[j], bool(nb.known),
                          int(nb.path_seq)) for j, nb in enumerate(neighbors)]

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
        return _Neighbor(nb.id, pos, off, plan, age, bool(nb.consensus), clear, bool(nb.known), int(nb.path_seq))

    def _finish(self, sol, k, x, base, v0, shifted, t0, beta, err, n_nbrs, dropped, kept_why: str | None = None) -> ControlResult:
        c = self.settings.controller
        planes = self.settings.avoidance.planes
        if kept_why is not None:  # no solve: the plan in force (shifted) flies on, told again
            sol = _NOT_SOLVED
        ok = sol.x is not None
        slack_max = 0.0
        if ok:
            U = sol.x[: self.nU].reshape(self.Hu, 3)
            U = np.minimum(np.maximum(U, self._u_min[:3]), self._u_max[:3])
            slack = sol.x[self.nU :].copy()
            if planes:  # the planes' width given up is relaxed_m, not a slack (see below)
                slack[self._col_av - self.nU : self._col_av - self.nU + self._n_av_slack] = 0.0
            slack_max = float(slack.max()) if slack.size else 0.0
            status = sol.solve_status
            reason = sol.status if sol.converged else f"{sol.status} (iterate used: primal residual {sol.primal_residual:.1e})"
            if self._relaxed_rows:
                reason += " (solved again without the rest rows and with the rate bounds of the shifted plan)"
        # a plane row may give up its shortfall and no more: an iterate beyond that (a cut-short
        # solve) is refused; what the slacks do give up is the width given up (relaxed_m)
        plane_slack = 0.0
        if ok and planes and self._n_av:
            Hu, Hp = self.Hu, self.Hp
            S = self._u[self._col_av : self._col_av + self._n_av_slack]  # (J,) each slot's largest shortfall
            s_av = np.minimum(np.maximum(sol.x[self._col_av : self._col_av + self._n_av_slack], 0.0), S) / np.where(S > 0, S, 1.0)  # (J,) in [0, 1]
            vals = self._A_vals[self._A_av].reshape(self._n_targets, Hp, 2 * Hu + 1)
            lo = self._l[self._row_av : self._row_av + self._n_av].reshape(self._n_targets, Hp)
            short = self._plane_short_scaled.reshape(self._n_targets, Hp)
            norms = self._M_norm[None, :]  # (1, Hp) a plane row's norm: scaled * norm = m
            kept = vals[:, :, : 2 * Hu] @ U[:, _XY].ravel()  # (J, Hp) scaled row units
            # m across what the shifted plan keeps (w asked less the whole shortfall), less
            # the solver's relative tolerance on a large shortfall
            across = np.where(np.isfinite(lo), (lo - (1.0 + 1e-3) * short - kept) * norms, -np.inf)
            plane_slack = float(across.max())
            self._relaxed_m = float((self._plane_below_m.reshape(self._n_targets, Hp) + s_av[:, None] * short * norms).max())  # below w
        if kept_why is not None:
            U, status, reason = shifted.copy(), SolveStatus.KEPT, kept_why
        elif planes and (not ok or plane_slack > PLANE_TOL_M) and self._pub is not None:
            # The planes' safe action: fly on the plan the neighbours were told (it ends at
            # rest and they drew their planes against it), and tell them it again.
            why = sol.status if not ok else f"an iterate {plane_slack * 1e3:.1f} mm across a separating plane"
            U, status, reason = shifted.copy(), SolveStatus.FALLBACK, f"fallback (published plan): {why}"
        elif not ok:
            U = np.zeros((self.Hu, 3))
            U = np.clip(U, np.asarray(c.u_min), np.asarray(c.u_max))
            status = SolveStatus.FALLBACK
            reason = f"fallback (brake): {sol.status}"
        predicted = base + self.M @ U
        # what the neighbours are told: the inputs, or with a lagging vehicle the velocities
        # of its predicted path (rolled out by the integrator, they give that very path)
        plan = np.diff(np.vstack([x[None, :], predicted]), axis=0) / self.T if self._model_lags else U
        self._expect = (k + 1, predicted)
        if status is SolveStatus.FALLBACK and not (planes and self._pub is not None):
            self.reset()
        else:
            self._prev_plan = U
            self._pub = (k, x.copy(), plan, predicted)
        self._last_cmd = U[0].copy()
        if self._lag:  # the model's state one tick on, under the command sent (a fit, when on, gives w instead)
            (a00, a01), (a10, a11) = self._step_A
            b0, b1 = self._step_B
            w0 = self._w_est
            self._v_est, self._w_est = a00 * v0 + a01 * w0 + b0 * U[0], a10 * v0 + a11 * w0 + b1 * U[0]
        self._last_k = k
        return ControlResult(
            command_m_s=U[0].copy(),
            plan_u_m_s=plan,
            commands_m_s=U.copy() if self._model_lags else None,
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
            relaxed_m=self._relaxed_m,
            path_lag_m=self.path_lag_m,
            slot_lag_m=self.slot_lag_m,
        )


def uncontrolled_result(position_m: Sequence[float], Hu: int, Hp: int, velocity_m_s: Sequence[float] | None = None,
                        T: float = 0.0) -> ControlResult:
    """The 'result' of an agent whose plan nobody knows: an anchor, which never moves (zero
    command, its position held), or, with ``velocity_m_s``, a vehicle flown by someone else,
    predicted at that constant velocity (its plan the velocity held, period ``T``)."""
    x = np.asarray(position_m, float)
    v = np.zeros(3) if velocity_m_s is None else np.asarray(velocity_m_s, float)
    return ControlResult(
        command_m_s=np.zeros(3),
        plan_u_m_s=np.repeat(v[None, :], Hu, axis=0),
        predicted_m=x[None, :] + T * np.arange(1.0, Hp + 1.0)[:, None] * v[None, :],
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
