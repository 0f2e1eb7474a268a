"""The control core against known answers: brute-force rollouts, the thesis's closed
forms, finite differences, and properties over random states."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from agentd.control.consensus import ConsensusPath, euler_consensus_stable
from agentd.control.errors import InvalidSettings, InvalidState
from agentd.control.mpc import AgentController, uncontrolled_result
from agentd.control.penalties import avoidance_penalty, connectivity_penalty
from agentd.control.prediction import input_to_position, rollout_plan, stacked_matrices
from agentd.control.settings import (
    AdaptiveBeta,
    AvoidanceSettings,
    ConnectivitySettings,
    ControllerSettings,
    MpcSettings,
    Obstacle,
    SolverSettings,
    Workspace,
)
from agentd.control.types import NeighborInfo, SolveStatus

TIGHT = SolverSettings(eps_abs=1e-9, eps_rel=1e-9, max_iter=100_000, check_termination=1)


def brute_force_PU(T: float, Hp: int, Hu: int) -> np.ndarray:
    """P_U (3Hp, 3Hu) by simulating x(k+1) = x(k) + T u(k) for each unit input."""
    cols = []
    for s in range(Hu):
        for a in range(3):
            U = np.zeros((Hu, 3))
            U[s, a] = 1.0
            x, col = np.zeros(3), []
            for t in range(Hp):
                x = x + T * U[min(t, Hu - 1)]
                col.append(x.copy())
            cols.append(np.concatenate(col))
    return np.array(cols).T


# ---------------------------------------------------------------- prediction
@pytest.mark.parametrize("T,Hp,Hu", [(0.1, 15, 10), (0.01, 5, 5), (0.2, 8, 1), (1.0, 3, 2)])
def test_PU_matches_a_brute_force_rollout(T, Hp, Hu):
    P_X, P_U = stacked_matrices(T, Hp, Hu)
    np.testing.assert_allclose(P_U, brute_force_PU(T, Hp, Hu), atol=1e-12)
    np.testing.assert_allclose(P_X, np.kron(np.ones((Hp, 1)), np.eye(3)))
    M = input_to_position(T, Hp, Hu)
    assert M.shape == (Hp, Hu)
    # the last column holds the input after the control horizon: T * max(0, t - Hu + 1)
    np.testing.assert_allclose(M[:, -1], T * np.maximum(0, np.arange(1, Hp + 1) - Hu + 1))


def test_bad_horizons_are_rejected():
    with pytest.raises(ValueError):
        input_to_position(0.1, 5, 6)
    with pytest.raises(InvalidSettings, match="controller.Hu"):
        ControllerSettings(Hp=5, Hu=6)
    with pytest.raises(InvalidSettings, match="controller.Hw"):
        ControllerSettings(Hp=5, Hu=3, Hw=6)
    with pytest.raises(InvalidSettings, match="controller.T"):
        ControllerSettings(T=-0.1)


def test_neighbour_rollout_shifts_its_plan_and_holds_the_last_input():
    T = 0.1
    plan = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])  # (L=3, 3)
    p = np.array([0.0, 0.0, 0.0])
    path = rollout_plan(p, plan, T, age=1, Hp=4)  # rows k..k+4, position was measured at k-1
    expected = [[0.1, 0, 0], [0.1, 0.1, 0], [0.1, 0.1, 0.1], [0.1, 0.1, 0.2], [0.1, 0.1, 0.3]]
    np.testing.assert_allclose(path, expected, atol=1e-12)
    np.testing.assert_allclose(rollout_plan(p, plan, T, age=0, Hp=2), [[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0]])


# ---------------------------------------------------------------- closed-form optimum
def thesis_cost(s: MpcSettings, x, d, nbrs, *, distributed: bool):
    """H and f of the thesis's formulas (2.40-2.45, 4.21-4.25), built from the stacked matrices."""
    c = s.controller
    P_U = brute_force_PU(c.T, c.Hp, c.Hu)
    P_X = np.kron(np.ones((c.Hp, 1)), np.eye(3))
    q_w = np.zeros(c.Hp)
    q_w[c.Hw - 1 :] = c.beta
    Q = np.kron(np.diag(q_w), np.eye(3))
    C = c.gamma * np.eye(3 * c.Hu)
    z = x - d
    n = len(nbrs)
    if distributed:
        Zsum = np.zeros(3 * c.Hp)
        for p, dj, u in nbrs:  # thesis (4.24): one communicated input held over the horizon
            Zsum += P_X @ (p - dj) + P_U @ np.tile(u, c.Hu)
        A = (Zsum + P_X @ z) / (n + 1)
        B = P_U / (n + 1)
        H = 2 * ((P_U - B).T @ Q @ (P_U - B) + C)
        f = 2 * (P_U - B).T @ Q @ (P_X @ z - A)
    else:
        q = (z + sum(p - dj for p, dj, _ in nbrs)) / (n + 1)
        H = 2 * (P_U.T @ Q @ P_U + C)
        f = 2 * P_U.T @ Q @ (P_X @ z - np.tile(q, c.Hp))
    return H, f


@pytest.mark.parametrize("arch", ["decentralized", "distributed"])
@pytest.mark.parametrize("Hw", [1, 4])
def test_unconstrained_optimum_is_the_closed_form(arch, Hw):
    rng = np.random.default_rng(3)
    s = MpcSettings(
        controller=ControllerSettings(
            T=0.1, Hp=12, Hu=6, Hw=Hw, architecture=arch, neighbor_prediction="constant_input",
            beta=2.0, gamma=0.5, smoothing_s=0.0, u_min=(-1e3,) * 3, u_max=(1e3,) * 3, solver=TIGHT,
        ),
        avoidance=AvoidanceSettings(mode="none"),
    )
    x, d = rng.normal(size=3), rng.normal(size=3)
    raw = [(rng.normal(size=3) * 3, rng.normal(size=3), rng.normal(size=3)) for _ in range(3)]
    nbrs = [NeighborInfo(f"n{i}", p, dj, u[None, :], age_ticks=0) for i, (p, dj, u) in enumerate(raw)]
    ctl = AgentController(s, "me", d, 3)
    res = ctl.step(0, x, nbrs)
    H, f = thesis_cost(s, x, d, raw, distributed=arch == "distributed")
    qp = ctl.qp_matrices()
    np.testing.assert_allclose(qp["H"], H, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(qp["f"], f, rtol=1e-9, atol=1e-12)
    U_star = -np.linalg.solve(H, f)
    assert res.status is SolveStatus.SOLVED
    np.testing.assert_allclose(res.plan_u_m_s.ravel(), U_star, rtol=1e-5, atol=1e-6)


def test_predefined_path_tracks_the_euler_consensus():
    starts = np.array([[0.0, 0, 1], [2, 0, 1], [1, 2, 1]])
    offsets = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, 1, 0]])
    graph = [[1], [2], [0]]  # a directed ring: has a spanning tree
    path = ConsensusPath(0.1, starts, offsets, graph)
    np.testing.assert_allclose(path.at(0), starts - offsets)
    r = path.at(400)
    np.testing.assert_allclose(r - r.mean(axis=0), 0.0, atol=1e-6)  # consensus reached
    # one Euler step of (4.2) by hand
    r0 = starts - offsets
    np.testing.assert_allclose(path.at(1)[0], r0[0] + 0.1 * (r0[1] - r0[0]))
    assert euler_consensus_stable(0.1, graph)[0]
    with pytest.raises(InvalidSettings, match="controller.T"):
        ConsensusPath(1.5, starts, offsets, [[1, 2], [0, 2], [0, 1]])  # T lambda_max = 4.5 > 2


def test_predefined_path_cost_is_the_closed_form():
    starts = np.array([[0.0, 0, 1], [2, 0, 1]])
    offsets = np.array([[1.0, 0, 0], [-1, 0, 0]])
    path = ConsensusPath(0.1, starts, offsets, [[1], [0]])
    s = MpcSettings(
        controller=ControllerSettings(T=0.1, Hp=8, Hu=4, reference="predefined_path", beta=1.0, gamma=0.1, smoothing_s=0.0,
                                      u_min=(-1e3,) * 3, u_max=(1e3,) * 3, solver=TIGHT),
        avoidance=AvoidanceSettings(mode="none"),
    )
    ctl = AgentController(s, "a", offsets[0], 1, path=path, agent_index=0)
    k, x = 3, np.array([0.2, 0.1, 1.0])
    res = ctl.step(k, x, [NeighborInfo("b", starts[1], offsets[1])])
    P_U = brute_force_PU(0.1, 8, 4)
    R = np.concatenate([path.at(k + t)[0] for t in range(1, 9)])
    H = 2 * (P_U.T @ P_U + 0.1 * np.eye(12))
    f = 2 * P_U.T @ (np.tile(x - offsets[0], 8) - R)
    np.testing.assert_allclose(res.plan_u_m_s.ravel(), -np.linalg.solve(H, f), rtol=1e-5, atol=1e-6)
    with pytest.raises(InvalidSettings):
        AgentController(s, "a", offsets[0], 1)  # predefined path needs the path


def test_adaptive_beta_follows_5_1():
    ab = AdaptiveBeta(enabled=True, beta_min=20, beta_max=100, e_r=3)
    assert ab.beta(0.0) == 100
    assert ab.beta(1.5) == pytest.approx(60)
    assert ab.beta(3.0) == 20 and ab.beta(10.0) == 20
    s = MpcSettings(controller=ControllerSettings(adaptive_beta=ab), avoidance=AvoidanceSettings(mode="none"))
    ctl = AgentController(s, "a", np.zeros(3), 1)
    res = ctl.step(0, np.zeros(3), [NeighborInfo("b", np.array([1.5, 0, 0]), np.zeros(3))])
    assert res.consensus_error_m == pytest.approx(0.75)  # q = mean of z: 0.75 away
    assert res.beta == pytest.approx(100 - 80 * 0.75 / 3)


# ---------------------------------------------------------------- soft penalties
def _h(P_U_h, x_h, O, U):
    a = x_h + (P_U_h @ U).reshape(-1, O.shape[1]) - O
    return np.sqrt(np.sum(a * a) / O.shape[0])


def _numeric_grad(fun, U, eps=1e-6):
    g = np.zeros_like(U)
    for i in range(U.size):
        e = np.zeros_like(U)
        e[i] = eps
        g[i] = (fun(U + e) - fun(U - e)) / (2 * eps)
    return g


@pytest.mark.parametrize("seed", range(5))
def test_soft_avoidance_gradient_and_hessian_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    T, Hp, Hu, D, k_d = 0.1, 6, 4, 0.5, 3.0
    M = input_to_position(T, Hp, Hu)
    P_U_h = np.kron(M, np.eye(2))  # horizontal rows and columns only
    x_h = rng.normal(size=2)
    O = np.repeat((x_h + rng.normal(size=2) * 0.5 + np.array([1.2, 0]))[None], Hp, axis=0)  # a static target
    U0 = rng.normal(size=2 * Hu) * 0.3
    rho = lambda U: k_d / (_h(P_U_h, x_h, O, U) - D) ** 2  # noqa: E731
    a = x_h[None] + (P_U_h @ U0).reshape(Hp, 2) - O
    assert _h(P_U_h, x_h, O, U0) > D + 0.05  # away from the clamp
    pen = avoidance_penalty(M, a[None], np.array([D]), k_d, eps=0.02, cap=1e9)
    np.testing.assert_allclose(pen.grad.ravel(), _numeric_grad(rho, U0), rtol=1e-5, atol=1e-8)
    # (4.14): Hessian = k [c/(Hp h) g g' - P_U'P_U], c = 1/h + 3/(h - D), g = P_U'a
    hess_num = np.array([_numeric_grad(lambda U: _numeric_grad(rho, U, 1e-5)[i], U0, 1e-5) for i in range(2 * Hu)])
    g = pen.Mta[0].ravel()
    hess_thesis = pen.rank_one[0] * np.outer(g, g) - pen.gain[0] * P_U_h.T @ P_U_h
    np.testing.assert_allclose(hess_thesis, hess_num, rtol=1e-3, atol=1e-4 * np.abs(hess_num).max())
    # math-notes: the -k P_U'P_U part is negative definite, the rank-one part we add is PSD
    assert np.linalg.eigvalsh(-pen.gain[0] * P_U_h.T @ P_U_h).max() < 0
    assert pen.rank_one[0] >= 0


@pytest.mark.parametrize("seed", range(5))
def test_soft_connectivity_gradient_matches_finite_differences(seed):
    rng = np.random.default_rng(10 + seed)
    T, Hp, Hu, E, k_c = 0.1, 5, 3, 2.25, 1.0
    M = input_to_position(T, Hp, Hu)
    P_U = np.kron(M, np.eye(3))
    x = rng.normal(size=3)
    O = np.repeat((x + rng.normal(size=3) * 0.2 + np.array([1.5, 0, 0]))[None], Hp, axis=0)
    U0 = rng.normal(size=3 * Hu) * 0.2
    tau = lambda U: k_c / (_h(P_U, x, O, U) - E) ** 2  # noqa: E731
    assert _h(P_U, x, O, U0) < E - 0.05
    a = x[None] + (P_U @ U0).reshape(Hp, 3) - O
    pen = connectivity_penalty(M, a[None], E, k_c, eps=0.02, cap=1e9)
    np.testing.assert_allclose(pen.grad.ravel(), _numeric_grad(tau, U0), rtol=1e-5, atol=1e-8)
    assert pen.gain[0] < 0  # k_tau is negative: the penalty pulls towards the neighbour
    # moving towards the neighbour lowers tau: the gradient points away from it
    assert np.dot(pen.grad[0], O[0] - x) < 0


def test_soft_gain_is_clamped_and_capped_inside_D():
    M = input_to_position(0.1, 5, 3)
    a = np.full((1, 5, 2), 0.1)  # h = 0.14 < D
    pen = avoidance_penalty(M, a, np.array([0.5]), k_d=10.0, eps=0.02, cap=500.0)
    assert np.all(np.isfinite(pen.grad)) and 0 < pen.gain[0] <= 500.0


# ---------------------------------------------------------------- QP properties
def _scene(rng, n_nbrs=3, spread=2.0):
    x = rng.normal(size=3) * spread
    nbrs = [
        NeighborInfo(f"n{i}", x + rng.normal(size=3) * spread, rng.normal(size=3), rng.uniform(-1, 1, (10, 3)), 1, bool(i % 2 == 0))
        for i in range(n_nbrs)
    ]
    return x, nbrs


OPTION_GRID = list(
    itertools.product(
        ["decentralized", "distributed"],
        ["none", "hard", "soft", "both"],
        [False, True],  # avoidance.quadratic
        ["none", "hard", "soft", "both"],  # connectivity
        [False, True],  # connectivity.quadratic
    )
)


@pytest.mark.parametrize("arch,av,quad,cn,cquad", OPTION_GRID)
def test_H_is_positive_semidefinite_in_every_option(arch, av, quad, cn, cquad):
    rng = np.random.default_rng(OPTION_GRID.index((arch, av, quad, cn, cquad)))
    s = MpcSettings(
        controller=ControllerSettings(architecture=arch),
        avoidance=AvoidanceSettings(mode=av, quadratic=quad),
        connectivity=ConnectivitySettings(mode=cn, quadratic=cquad),
        obstacles=(Obstacle((0.5, 0.5), 0.2),),
    )
    ctl = AgentController(s, "me", np.zeros(3), 3)
    for k in range(4):
        x, nbrs = _scene(rng, spread=0.8)  # close neighbours: large soft gains
        res = ctl.step(k, x, nbrs)
        H = ctl.qp_matrices()["H"]
        np.testing.assert_allclose(H, H.T, atol=1e-12)
        eig = np.linalg.eigvalsh(H)
        assert eig.min() >= -1e-9 * max(1.0, eig.max()), (k, eig.min())
        assert res.status is not SolveStatus.FALLBACK, res.solver_status


def test_a_slack_keeps_an_agent_inside_D_feasible_and_it_backs_off():
    """The thesis's linearised rows: a slack keeps the QP feasible inside D."""
    s = MpcSettings(controller=ControllerSettings(), avoidance=AvoidanceSettings(mode="hard", D=0.5, hard_form="per_step"))
    ctl = AgentController(s, "a", np.zeros(3), 1)
    x = np.array([0.0, 0.0, 1.0])
    other = NeighborInfo("b", np.array([0.3, 0.0, 1.0]), np.zeros(3), None, age_ticks=0)
    res = ctl.step(0, x, [other])
    assert res.status is SolveStatus.SOLVED, res.solver_status
    assert res.slack_active and res.slack_max > 0.01
    assert res.command_m_s[0] < -0.1  # it moves away from b (b is at +x)


def test_the_thesis_rows_have_a_slack_each_so_a_row_one_step_needs_relaxes_no_other():
    """The thesis's rows at every step, started 0.3 m from a neighbour (D = 0.5): only the
    first step cannot keep D (the inputs are bounded), and only its row may give way. With
    one slack shared by the slot's rows at coefficient 1 (ee8f6c3 to 5633dc6) every row got
    what the first one needed, and the plan flew to 3 mm of the neighbour; swap-polygon-30
    then came below D in every seed (0.036-0.094 m in the batch simulator)."""
    s = MpcSettings(controller=ControllerSettings(),
                    avoidance=AvoidanceSettings(mode="hard", D=0.5, hard_form="per_step", hard_steps=0))
    ctl = AgentController(s, "a", np.zeros(3), 1)
    other = NeighborInfo("b", np.array([0.3, 0.0, 1.0]), np.zeros(3), None, age_ticks=0)
    res = ctl.step(0, np.array([0.0, 0.0, 1.0]), [other])
    assert res.status is SolveStatus.SOLVED, res.solver_status
    d = np.hypot(*(res.predicted_m[:, :2] - other.position_m[:2]).T)  # (Hp,) m at steps 1..Hp
    reach = 0.3 + np.arange(1, ctl.Hp + 1) * ctl.T * s.controller.u_max[0]  # the farthest step t can be
    can = reach >= 0.5
    assert can[-1] and not can[0]
    assert (d[can] >= 0.5 - 1e-6).all(), np.round(d, 3)  # every row that can hold, holds


def test_planes_inside_D_need_no_slack_and_never_close_in():
    """Separating planes, a pair already inside D (a bad start): a row may give up what
    standing still falls short of, and no more, so the QP is feasible without a safety
    slack, the width given up is reported and shrinks as the plan takes width back, and no
    predicted step comes closer to b than now, whatever pulls it there."""
    s = MpcSettings(controller=ControllerSettings(), avoidance=AvoidanceSettings(D=0.5))
    assert s.avoidance.planes  # the default
    ctl = AgentController(s, "a", np.zeros(3), 1)
    x = np.array([0.0, 0.0, 1.0])
    b = np.array([0.3, 0.0, 1.0])
    other = NeighborInfo("b", b, np.array([0.5, 0.0, 0.0]), None, age_ticks=0)  # the consensus pulls a onto b
    relaxed = []
    for k in range(5):
        res = ctl.step(k, x, [other])
        assert res.status is SolveStatus.SOLVED, res.solver_status
        assert not res.slack_active
        relaxed.append(res.relaxed_m)
        gap = np.linalg.norm(res.predicted_m[:, :2] - b[:2], axis=1)
        assert gap.min() >= np.linalg.norm(x[:2] - b[:2]) - 2e-3, gap
        x = x + 0.1 * res.command_m_s
    # 0.3 m apart where the planes ask 2 w > 0.6 m: width is given up at first and taken
    # back tick by tick, at most one tick at full speed each (the plan moves a away from b)
    assert relaxed[0] > 0.03 and relaxed[-1] < 0.5 * relaxed[0], relaxed
    assert all(later <= earlier + 1e-9 for earlier, later in zip(relaxed, relaxed[1:])), relaxed  # never given up again
    assert np.linalg.norm(x[:2] - b[:2]) > 0.3 + 0.1, x


def test_a_failed_solve_brakes_and_is_reported_not_raised():
    s = MpcSettings(
        controller=ControllerSettings(solver=SolverSettings(backend="osqp", max_iter=1, check_termination=1, accept_residual=0.0)),
        avoidance=AvoidanceSettings(mode="both"),
    )
    ctl = AgentController(s, "a", np.zeros(3), 1)
    res = ctl.step(0, np.array([0.0, 0, 1]), [NeighborInfo("b", np.array([3.0, 1, 1]), np.zeros(3))])
    assert res.status is SolveStatus.FALLBACK and res.fallback
    assert "fallback" in res.solver_status
    np.testing.assert_array_equal(res.command_m_s, np.zeros(3))
    np.testing.assert_allclose(res.predicted_m, np.repeat([[0.0, 0, 1]], 15, axis=0))


@pytest.mark.parametrize(
    "bad",
    [
        dict(position_m=[np.nan, 0, 0]),
        dict(position_m=[0, 0]),
        dict(nbr_pos=[0, np.inf, 0]),
        dict(nbr_plan=np.full((10, 3), np.nan)),
        dict(nbr_plan=np.zeros((10, 2))),
        dict(nbr_off=[0, 0, np.nan]),
    ],
)
def test_non_finite_or_malformed_states_are_rejected_clearly(bad):
    ctl = AgentController(MpcSettings(), "a", np.zeros(3), 1)
    nb = NeighborInfo("b", np.array(bad.get("nbr_pos", [1.0, 1, 1])), np.array(bad.get("nbr_off", [0.0, 0, 0])), bad.get("nbr_plan"))
    with pytest.raises(InvalidState, match="position_m|plan_u_m_s|offset_m"):
        ctl.step(0, bad.get("position_m", [0.0, 0, 0]), [nb])


def test_one_problem_object_serves_every_tick_and_stale_rows_are_cleared():
    """The sparsity pattern is fixed: neighbours come and go, OSQP is set up once, and the
    persistent problem gives the same answer as a freshly built one."""
    s = MpcSettings(
        # no move suppression: it weighs the change from the last command, which a fresh one lacks
        controller=ControllerSettings(smoothing_s=0.0, solver=SolverSettings(eps_abs=1e-7, eps_rel=1e-7)),
        # the thesis's rows: the planes carry the published plan from tick to tick, so a
        # fresh controller would not be the same problem (tests/test_safety.py flies them)
        avoidance=AvoidanceSettings(mode="both", linearization="zero", hard_form="per_step"),
        connectivity=ConnectivitySettings(mode="both", E=3.0),
        obstacles=(Obstacle((1.0, 1.0), 0.1),),
    )
    rng = np.random.default_rng(7)
    live = AgentController(s, "me", np.zeros(3), 4)
    solver = None
    for k, n in enumerate([4, 2, 0, 3, 1, 4]):
        x, nbrs = _scene(rng, n_nbrs=n, spread=1.0)
        got = live.step(k, x, nbrs)
        if solver is None:
            solver = live._qp._solver
        assert live._qp._solver is solver  # never set up again
        fresh = AgentController(s, "me", np.zeros(3), 4).step(k, x, nbrs)
        np.testing.assert_allclose(got.command_m_s, fresh.command_m_s, atol=2e-3)


def test_workspace_bounds_hold_on_every_predicted_position():
    ws = Workspace((-1.0, -1.0, 0.5), (1.0, 1.0, 2.0))
    s = MpcSettings(controller=ControllerSettings(u_min=(-2,) * 3, u_max=(2,) * 3), avoidance=AvoidanceSettings(mode="none"), workspace=ws)
    ctl = AgentController(s, "a", np.zeros(3), 1)
    # the consensus pulls it far outside the room (+x, -z)
    res = ctl.step(0, np.array([0.9, 0.0, 0.6]), [NeighborInfo("b", np.array([6.0, 0.0, -3.0]), np.zeros(3))])
    assert res.status is SolveStatus.SOLVED
    assert res.predicted_m[:, 0].max() <= 1.0 + 1e-3 and res.predicted_m[:, 2].min() >= 0.5 - 1e-3
    assert res.command_m_s[0] > 0  # it still moves towards the wall
    # outside the room already: feasible thanks to the slack, and it heads back in
    res = ctl.step(1, np.array([1.3, 0.0, 1.0]), [NeighborInfo("b", np.array([1.3, 0.0, 1.0]), np.zeros(3))])
    assert res.status is SolveStatus.SOLVED and res.command_m_s[0] < 0


def test_anchor_result_never_moves():
    r = uncontrolled_result([1.0, 2.0, 3.0], Hu=4, Hp=6)
    assert r.status is SolveStatus.UNCONTROLLED
    np.testing.assert_array_equal(r.command_m_s, 0.0)
    assert r.predicted_m.shape == (6, 3)


# ---------------------------------------------------------------- properties
finite = st.floats(-20, 20, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)


@st.composite
def problems(draw):
    c = ControllerSettings(
        T=draw(st.sampled_from([0.01, 0.05, 0.1])),
        Hp=(Hp := draw(st.integers(1, 15))),
        Hu=draw(st.integers(1, Hp)),
        architecture=draw(st.sampled_from(["decentralized", "distributed"])),
        neighbor_prediction=draw(st.sampled_from(["shifted_plan", "constant_input"])),
        beta=draw(st.floats(0.1, 1e3)),
        gamma=draw(st.floats(1e-3, 1e3)),
        u_min=(-(um := draw(st.floats(0.05, 5.0))),) * 3,
        u_max=(um,) * 3,
    )
    av = AvoidanceSettings(
        mode=draw(st.sampled_from(["none", "hard", "soft", "both"])),
        D=draw(st.floats(0.1, 1.0)),
        hard_form=draw(st.sampled_from(["average", "per_step"])),
        hard_shape=draw(st.sampled_from(["squared", "tangent"])),
        linearization=draw(st.sampled_from(["zero", "shifted_plan"])),
        k_d=draw(st.floats(0, 50)),
        quadratic=draw(st.booleans()),
    )
    cn = ConnectivitySettings(mode=draw(st.sampled_from(["none", "hard", "soft", "both"])), E=av.D + draw(st.floats(0.1, 5.0)), quadratic=draw(st.booleans()))
    obstacles = tuple(Obstacle((draw(finite), draw(finite)), draw(st.floats(0, 1))) for _ in range(draw(st.integers(0, 2))))
    ws = draw(st.sampled_from([Workspace(), Workspace((-5, -5, 0), (5, 5, 3))]))
    s = MpcSettings(c, av, cn, ws, obstacles)
    n = draw(st.integers(0, 4))
    nbrs = [
        NeighborInfo(
            f"n{i}",
            draw(vec3),
            draw(vec3) * 0.2,
            draw(st.one_of(st.none(), st.integers(1, 12).map(lambda L: np.full((L, 3), 0.3)))),
            draw(st.integers(0, 3)),
            draw(st.booleans()),
        )
        for i in range(n)
    ]
    ticks = [(draw(vec3), nbrs) for _ in range(draw(st.integers(1, 3)))]
    return s, draw(vec3) * 0.2, max(n, draw(st.integers(0, 4))), ticks


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(problems())
def test_commands_are_finite_and_within_bounds_for_random_problems(problem):
    s, offset, max_nbrs, ticks = problem
    ctl = AgentController(s, "me", offset, max_nbrs)
    lo, hi = np.array(s.controller.u_min), np.array(s.controller.u_max)
    for k, (x, nbrs) in enumerate(ticks):
        res = ctl.step(k, x, nbrs)
        assert np.all(np.isfinite(res.command_m_s)) and np.all(np.isfinite(res.plan_u_m_s))
        assert np.all(res.plan_u_m_s >= lo - 1e-9) and np.all(res.plan_u_m_s <= hi + 1e-9)
        assert res.plan_u_m_s.shape == (s.controller.Hu, 3) and res.predicted_m.shape == (s.controller.Hp, 3)
        assert res.neighbors_used + res.neighbors_dropped == len(nbrs)
        # ... and solved: the slacks keep every one of these problems feasible, so braking
        # instead (the fallback) is a solver failure (0 of 5418 random ticks measured)
        assert res.status is not SolveStatus.FALLBACK, res.solver_status
        # an agent with somebody to form with, far from them, is commanded (braking always
        # would pass every check above)
        z = [x - offset] + [nb.position_m - nb.offset_m for nb in nbrs if nb.consensus]
        if len(z) > 1 and np.linalg.norm(np.mean(z, axis=0) - z[0]) > 0.5:
            assert np.abs(res.command_m_s).max() > 0, (res.solver_status, res.consensus_error_m)


@st.composite
def free_problems(draw):
    """An agent far from its consensus target with nothing in the way: no avoidance, no
    connectivity, an open room, neighbours that send no plan (so the target, the mean of the
    virtual agents plus its offset, stands still). The weights keep the best command well
    above the solver's tolerance: beta T / gamma >= 0.05."""
    T = draw(st.sampled_from([0.01, 0.05, 0.1]))
    beta = draw(st.floats(0.1, 1e3))
    um = draw(st.floats(0.05, 5.0))
    c = ControllerSettings(
        T=T, Hp=(Hp := draw(st.integers(1, 15))), Hu=draw(st.integers(1, Hp)),
        architecture=draw(st.sampled_from(["decentralized", "distributed"])),
        beta=beta, gamma=beta * T / draw(st.floats(0.05, 1e3)), u_min=(-um,) * 3, u_max=(um,) * 3,
    )
    s = MpcSettings(c, AvoidanceSettings(mode="none"), ConnectivitySettings(mode="none"))
    nbrs = [NeighborInfo(f"n{i}", draw(vec3), draw(vec3) * 0.2, None, draw(st.integers(0, 3)), True)
            for i in range(draw(st.integers(1, 4)))]
    return s, draw(vec3), draw(vec3) * 0.2, nbrs


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(free_problems())
def test_an_unobstructed_agent_moves_towards_its_consensus_target(problem):
    s, x, offset, nbrs = problem
    z = np.array([x - offset] + [nb.position_m - nb.offset_m for nb in nbrs])
    target = z.mean(axis=0) + offset  # x* = q + d: the consensus of the virtual agents, shifted by its offset
    far_m = float(np.linalg.norm(target - x))
    assume(far_m > 0.5)
    res = AgentController(s, "me", offset, len(nbrs)).step(0, x, nbrs)
    assert res.status is SolveStatus.SOLVED, res.solver_status
    assert res.consensus_error_m == pytest.approx(far_m, rel=1e-9)
    u = res.command_m_s
    after_m = float(np.linalg.norm(x + s.controller.T * u - target))
    assert np.dot(u, target - x) > 0 and after_m < far_m, (u, far_m, after_m)


def test_swirl_turns_the_repulsion_so_agents_pass_on_the_right():
    """Head-on towards a neighbour (east), the turned repulsion sends the agent south: its right."""

    def command(swirl):
        s = MpcSettings(
            controller=ControllerSettings(T=0.1, architecture="decentralized"),
            avoidance=AvoidanceSettings(mode="soft", D=0.5, k_d=5.0, swirl_deg=swirl),
        )
        ctl = AgentController(s, "a", np.array([2.0, 0.0, 0.0]), 1)
        # its consensus target x* = q + d = (1.5, 0, 1) lies beyond the neighbour, straight east
        other = NeighborInfo("b", np.array([1.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0]), None, age_ticks=0)
        return ctl.step(0, np.array([0.0, 0.0, 1.0]), [other]).command_m_s

    straight, turned = command(0.0), command(20.0)
    assert abs(straight[1]) < 1e-6  # symmetric: no lateral command
    assert turned[1] < -1e-3  # south, the agent's right
    with pytest.raises(InvalidSettings, match="swirl_deg"):
        AvoidanceSettings(swirl_deg=95.0)


# ---------------------------------------------------------------- vehicles that lag
@pytest.mark.parametrize("tau", [0.0, 0.3])
def test_the_velocity_lag_is_learned_from_the_measured_velocity(tau):
    """A first-order plant of time constant tau, flown back and forth past a neighbour:
    the model takes tau from the measured velocity alone (0 stays exactly 0, the
    thesis's model), and the tube is zero on the lag-free point."""
    from sim.plants.kinematic import KinematicPlant

    s = MpcSettings(avoidance=AvoidanceSettings(D=0.5))
    assert s.controller.identify_velocity_lag and s.controller.velocity_tau_s == 0.0  # the defaults
    ctl = AgentController(s, "a", np.zeros(3), 1)
    plant = KinematicPlant.at([0.0, 0.0, 1.0], tau_s=tau)
    for k in range(80):
        goal = np.array([2.0 if (k // 20) % 2 == 0 else -2.0, 0.0, 0.0])  # the neighbour sets where the consensus is
        other = NeighborInfo("b", goal + np.array([0.0, 3.0, 1.0]), np.array([0.0, 3.0, 0.0]), None, age_ticks=0)
        res = ctl.step(k, plant.position_m, [other], plant.velocity_m_s)
        assert res.status is SolveStatus.SOLVED, res.solver_status
        plant.step(res.command_m_s, 0.1)
    if tau == 0.0:
        assert ctl.tau_s == 0.0 and ctl.tracking_error_m < 1e-9
    else:
        assert abs(ctl.tau_s - tau) < 0.1 * tau, ctl.tau_s
        assert ctl.tracking_error_m < 0.02  # the learned model predicts the lagging plant


def test_the_vehicle_class_rate_bound_holds_once_the_model_lags():
    """controller.vehicle_a_max (with a_max = 0): a kinematic point's command changes freely;
    once the model has a lag (set, or learned) the command changes by at most
    vehicle_a_max T per tick (within the solver's tolerance); a_max > 0 always wins."""

    def largest_change(follows: bool = True, **kw):
        """The largest change of the command over 8 ticks; the vehicle flies its model's
        response to the commands (follows), or 1 m/s east whatever it is told."""
        from agentd.control.prediction import lag_step

        ctl = AgentController(MpcSettings(controller=ControllerSettings(identify_velocity_lag=False, **kw)), "a", np.zeros(3), 1)
        A, B, C, Dd = lag_step(0.1, 0.0, ctl.tau_s)
        x, s = np.array([0.0, 0.0, 1.0]), np.zeros((2, 3))
        last = np.zeros(3)
        worst = 0.0
        for k, goal_x in enumerate([30.0] * 4 + [-30.0] * 4):  # east at full speed, then the consensus jumps west
            nb = NeighborInfo("b", np.array([goal_x, 0.0, 1.0]), np.zeros(3), None, age_ticks=0)
            res = ctl.step(k, x if follows else np.array([0.1 * k, 0.0, 1.0]), [nb], s[0] if follows else last)
            assert res.status is SolveStatus.SOLVED, res.solver_status
            if k:
                worst = max(worst, float(np.abs(res.command_m_s - last).max()))
            last = res.command_m_s
            x, s = x + C @ s + Dd * last, A @ s + np.outer(B, last)
        return worst, ctl.tau_s, ctl.a_scale

    assert largest_change()[:2] == (pytest.approx(2.0, abs=1e-3), 0.0)  # the point: +1 to -1 m/s in one tick
    worst, tau, scale = largest_change(velocity_tau_s=0.3)
    assert tau == 0.3 and scale == 1.0 and 0.4 < worst <= 5.0 * 0.1 * (1 + 1e-3)  # vehicle_a_max = 5 m/s^2 at T = 0.1 s
    # a vehicle that does not follow its model: the class's bound falls (_adapt_acceleration), never above 5 m/s^2
    worst, tau, scale = largest_change(False, velocity_tau_s=0.3)
    assert scale < 1.0 and worst <= 5.0 * 0.1 * (1 + 1e-3)
    assert largest_change(velocity_tau_s=0.3, a_max=2.0)[0] <= 2.0 * 0.1 * (1 + 1e-3)
    assert largest_change(velocity_tau_s=0.3, vehicle_a_max=0.0)[0] > 1.0


def test_the_learned_lag_is_off_for_the_thesis_rows_and_when_asked():
    thesis = MpcSettings(avoidance=AvoidanceSettings(hard_form="per_step"))
    off = MpcSettings(controller=ControllerSettings(identify_velocity_lag=False))
    for s in (thesis, off):
        ctl = AgentController(s, "a", np.zeros(3), 1)
        v = np.array([0.5, 0.0, 0.0])
        for k in range(30):  # a plant that keeps 0.5 m/s whatever it is told: a lag the fit would see
            ctl.step(k, np.array([0.05 * k, 0.0, 1.0]), [], v)
        assert ctl.tau_s == 0.0


def test_move_suppression_adds_the_first_differences_to_the_cost():
    """smoothing_s: lam sum_s |u(s) - u(s-1)|^2 with u(-1) the last command, lam = beta
    (s^2 / T)^2, s = min(smoothing_s, a fifth of the horizon Hp T): H gains 2 lam D'D per
    axis and f[0] gains -2 lam u(-1). Here the horizon is 0.8 s: 0.3 s acts as 0.16 s."""
    base = dict(T=0.1, Hp=8, Hu=4, beta=2.0, gamma=0.5, u_min=(-1e3,) * 3, u_max=(1e3,) * 3, solver=TIGHT)
    nbr = [NeighborInfo("b", np.array([1.0, 2.0, 1.0]), np.zeros(3), None, age_ticks=0)]
    out = {}
    for sm in (0.0, 0.3):
        s = MpcSettings(controller=ControllerSettings(smoothing_s=sm, **base), avoidance=AvoidanceSettings(mode="none"))
        ctl = AgentController(s, "a", np.zeros(3), 1)
        ctl.step(0, np.zeros(3), nbr)
        last = ctl._last_cmd.copy()
        assert np.linalg.norm(last) > 0.1
        ctl.step(1, np.array([0.1, 0.0, 0.0]), nbr)
        out[sm] = (ctl.qp_matrices(), last)
    lam = 2.0 * (min(0.3, 0.2 * 8 * 0.1) ** 2 / 0.1) ** 2
    Dm = np.eye(4) - np.eye(4, k=-1)
    np.testing.assert_allclose(out[0.3][0]["H"] - out[0.0][0]["H"], np.kron(2 * lam * Dm.T @ Dm, np.eye(3)), rtol=1e-9, atol=1e-9)
    df = (out[0.3][0]["f"] - out[0.0][0]["f"]).reshape(4, 3)
    np.testing.assert_allclose(df[0], -2 * lam * out[0.3][1], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(df[1:], 0.0, atol=1e-12)


def test_a_lagging_vehicle_keeps_a_second_buffer_from_a_post():
    """A post takes no share of a vehicle's stray: once the model has a velocity lag the
    post's plane keeps D + 2 buffer from its surface, the point keeps D + buffer (plus the
    between-ticks chord, below a millimetre here, and the tube). The agent is pulled straight through
    the post, so its plan presses against the plane."""
    post = Obstacle((0.0, 0.0), 0.2)

    def closest_to_surface(tau_s):
        s = MpcSettings(controller=ControllerSettings(identify_velocity_lag=False, velocity_tau_s=tau_s),
                        obstacles=(post,))
        ctl = AgentController(s, "a", np.zeros(3), 1)
        x, v = np.array([-1.2, 0.0, 1.0]), np.zeros(3)
        nb = NeighborInfo("b", np.array([5.0, 0.0, 1.0]), np.zeros(3), None, age_ticks=0)
        closest = np.inf
        for k in range(20):  # the vehicle flies its model's first predicted step
            res = ctl.step(k, x, [nb], v)
            assert res.status is SolveStatus.SOLVED, res.solver_status
            # less the tube this tick's rows added (the model's stray; zero on the point)
            closest = min(closest, float(np.linalg.norm(res.predicted_m[:, :2], axis=1).min()) - ctl.tracking_error_m)
            x, v = res.predicted_m[0], (res.predicted_m[0] - x) / s.controller.T
        return closest - post.radius_m

    D, b = AvoidanceSettings().D, AvoidanceSettings().buffer_m
    point, lagging = closest_to_surface(0.0), closest_to_surface(0.3)
    assert D + b - 1e-3 <= point < D + b + 0.02, point  # it does press against the plane
    assert D + 2 * b - 1e-3 <= lagging < D + 2 * b + 0.02, lagging


def test_an_agent_that_makes_progress_past_a_post_takes_no_deadlock_escape():
    """The deadlock watch compares the error with its best so far: an agent that goes
    round a post, its plan pressed against the post's plane but its error falling, never
    steers for a sub-goal (one that did lost about 2 s on each post), and arrives."""
    for y0 in (0.0, 0.2, 0.4):
        s = MpcSettings(controller=ControllerSettings(), obstacles=(Obstacle((0.0, 0.0), 0.2),))
        ctl = AgentController(s, "a", np.zeros(3), 1)
        x = np.array([-1.5, y0, 1.0])
        b = NeighborInfo("b", np.array([1.5, 0.0, 1.0]), np.zeros(3), None, age_ticks=0)  # still: a flies to b's plane
        for k in range(48):
            res = ctl.step(k, x, [b])
            assert res.status is SolveStatus.SOLVED, res.solver_status
            x = x + s.controller.T * res.command_m_s
        assert ctl.escapes == 0, y0
        assert np.linalg.norm(x[:2] - b.position_m[:2]) < 0.66, (y0, x)


def test_a_held_agent_escapes_to_the_right_and_ends_the_escape_at_its_sub_goal():
    """No right-hand turn to break the symmetry: an agent pulled straight through a still
    neighbour stops at their plane; after deadlock_s without progress it steers for the
    sub-goal on the right of the plane (b on its left), gives the sub-goal up once there
    (before the 3 deadlock_s limit), goes round b and reaches its target beyond b."""
    s = MpcSettings(controller=ControllerSettings(), avoidance=AvoidanceSettings(right_hand_deg=0.0))
    window = round(s.avoidance.deadlock_s / s.controller.T)
    ctl = AgentController(s, "a", np.array([1.5, 0.0, 0.0]), 1)  # the target: 1.5 m beyond b
    x = np.array([-1.5, 0.0, 1.0])
    b = NeighborInfo("b", np.array([0.0, 0.0, 1.0]), np.zeros(3), None, age_ticks=0)
    taken = ended = None
    for k in range(100):
        res = ctl.step(k, x, [b])
        assert res.status is SolveStatus.SOLVED, res.solver_status
        x = x + s.controller.T * res.command_m_s
        if taken is None and ctl.escapes:
            taken, until = k, ctl._escape_until
            assert ctl._escape_goal[1] < -1.0, ctl._escape_goal  # on the right of a heading +x: -y
        if taken is not None and ended is None and ctl._escape_until is None:
            ended = k
        assert np.linalg.norm(x[:2]) > 0.6 - 1e-3, (k, x)  # b's plane held
    assert taken is not None and taken >= window, taken  # only after deadlock_s of no progress
    assert ended is not None and ended < until, (ended, until)  # the sub-goal reached, not timed out
    assert ctl.escapes == 1
    assert np.linalg.norm(x[:2] - np.array([1.5, 0.0])) < 0.05, x


def test_an_agent_held_within_D_of_its_slot_takes_a_sub_goal_after_3_deadlock_s():
    """Near the slot a stop is mostly a neighbour settling, so the watch waits 3 deadlock_s
    there (not 1) before a sub-goal; but it does take one. a's slot is 0.3 m short of a
    still neighbour b, inside the 0.6 m that their plane keeps: a stops at the plane 0.3 m
    from its slot, and after 3 deadlock_s of that it steers for a sub-goal. Before, an
    agent within D of its slot counted as making progress and never took one (generated
    row-gates fleets stalled 0.3-0.6 m from their slots for good); within the buffer it
    still does (test_an_agent_that_makes_progress_past_a_post_takes_no_deadlock_escape)."""
    s = MpcSettings(controller=ControllerSettings(), avoidance=AvoidanceSettings(right_hand_deg=0.0))
    window = round(s.avoidance.deadlock_s / s.controller.T)
    ctl = AgentController(s, "a", np.array([-0.3, 0.0, 0.0]), 1)  # the slot: 0.3 m west of b
    x = np.array([-1.5, 0.0, 1.0])
    b = NeighborInfo("b", np.array([0.0, 0.0, 1.0]), np.zeros(3), None, age_ticks=0)
    stopped = taken = None
    for k in range(80):
        res = ctl.step(k, x, [b])
        assert res.status is SolveStatus.SOLVED, res.solver_status
        moved = float(np.linalg.norm(s.controller.T * res.command_m_s))
        x = x + s.controller.T * res.command_m_s
        if stopped is None and moved < 1e-3:
            stopped = k
            assert 0.25 < float(np.linalg.norm(x[:2] - [-0.3, 0.0])) < s.avoidance.D, x  # held within D of the slot
        if taken is None and ctl.escapes:
            taken = k
    assert stopped is not None and taken is not None, (stopped, taken)
    assert stopped + 3 * window - 10 <= taken <= stopped + 3 * window + 2, (stopped, taken)
    # in a moving formation's frame (here a path of one waypoint) a lag within D of a slot is
    # tracking: no sub-goal, a point at rest, that would leave the frame
    from agentd.control.path import FormationPath, PathSettings

    ctl = AgentController(s, "a", np.array([-0.3, 0.0, 0.0]), 1)
    ctl.set_path(FormationPath.from_settings(PathSettings(waypoints_m=((0.0, 0.0, 1.0),)), s.controller.T), tracks=False)
    x = np.array([-1.5, 0.0, 1.0])
    for k in range(80):
        res = ctl.step(k, x, [b])
        x = x + s.controller.T * res.command_m_s
    assert ctl.escapes == 0 and 0.25 < float(np.linalg.norm(x[:2] - [-0.3, 0.0])) < s.avoidance.D, x


def test_in_a_gate_the_smaller_id_backs_away_and_the_other_keeps_its_way(monkeypatch):
    """Two agents meet head-on in a gate between two posts, too narrow for both (no
    right-hand turn to break the symmetry). Going right would take either into a post, so
    the pair's order decides: "a" (the smaller id) steers for a sub-goal behind it, "b"
    takes no sub-goal and goes through, then "a" follows. Before, both steered right into
    the posts at the same tick and met again a second later (84 steps, this one 66)."""
    from agentd.config.mission import parse_mission
    from sim.batch.trial import run_trial

    mission = parse_mission({
        "mission": {"name": "gate"},
        "controller": {"T": 0.1, "Hp": 15, "Hu": 10},
        "avoidance": {"right_hand_deg": 0.0},
        "sim": {"max_steps": 120},
        "obstacles": [{"center": [0.0, y], "radius": 0.2} for y in (0.85, -0.85)],
        "agents": [{"id": "a", "start": [-1.5, 0.0, 1.0], "offset": [1.5, 0.0, 0.0]},
                   {"id": "b", "start": [1.5, 0.0, 1.0], "offset": [-1.5, 0.0, 0.0]}],
    })
    escapes = []
    watch = AgentController._watch_deadlock

    def logged(self, k, x, err, sol):
        before = self.escapes
        watch(self, k, x, err, sol)
        if self.escapes != before:
            escapes.append((k, self.id, np.asarray(x, float).copy(), self._escape_goal.copy()))

    monkeypatch.setattr(AgentController, "_watch_deadlock", logged)
    r = run_trial(mission, 0)
    assert escapes, "the pair never stalled in the gate"
    k0, who, x, goal = escapes[0]
    assert who == "a" and all(e[0] > k0 for e in escapes if e[1] == "b"), escapes
    assert goal[0] < x[0] - 1.0 and abs(goal[1]) < 0.1, (x, goal)  # straight back, out of the gate
    assert r.reached_step is not None and r.reached_step < 90, r.reached_step
    assert r.min_pair_distance_continuous_m() >= 0.5 and r.min_obstacle_clearance_continuous_m() >= 0.5


def _time_to_close(T: float, n: int, **controller) -> float | None:
    """A fully connected fleet of n + 1 distributed agents, each 0.15 m off its slot (no
    saturation, no plane near): the time (s) its formation error takes to fall to 1/e."""
    s = MpcSettings(controller=ControllerSettings(T=T, **controller))
    N = n + 1
    offs = [np.array([3.0 * i, 0.0, 0.0]) for i in range(N)]
    X = [offs[i] + np.array([0.0, 0.15 * (-1) ** i, 1.0]) for i in range(N)]
    ctls = [AgentController(s, f"a{i}", offs[i], n) for i in range(N)]
    plans: list = [None] * N
    heard = [x.copy() for x in X]  # what the neighbours published last tick, as the batch simulator delivers it
    e0 = None
    for k in range(int(3.0 / T)):
        Z = np.array([X[i] - offs[i] for i in range(N)])
        e = float(np.abs(Z[:, 1] - Z[:, 1].mean()).max())
        e0 = e if e0 is None else e0
        if e <= e0 / math.e:
            prev = float(np.abs(Zp[:, 1] - Zp[:, 1].mean()).max())
            return (k - 1 + (math.log(prev / e0) + 1.0) / math.log(prev / e)) * T  # the crossing, interpolated
        res = [ctls[i].step(k, X[i], [NeighborInfo(f"a{j}", heard[j], offs[j], plans[j], age_ticks=1)
                                      for j in range(N) if j != i]) for i in range(N)]
        heard, Zp = [x.copy() for x in X], Z
        for i in range(N):
            X[i] = X[i] + T * res[i].command_m_s
            plans[i] = res[i].plan_u_m_s
    return None


@pytest.mark.parametrize("n", [1, 3])
def test_the_formation_closes_at_the_convergence_time_on_any_clock(n):
    """Weights from controller.convergence_time_s (0.5 s): the formation error of a fully
    connected fleet falls to 1/e in that time at T = 0.1, 0.05, 0.02 and 0.01 s alike, with
    and without move suppression. (With beta solved for a still target the neighbours'
    share of the reference made a pair take 0.7 s at T = 0.1, and 0.3 s of move
    suppression over the 0.15 s horizon at T = 0.02 kept the agents from moving at all.)"""
    for smoothing in (0.3, 0.0):
        times = {T: _time_to_close(T, n, smoothing_s=smoothing) for T in (0.1, 0.05, 0.02, 0.01)}
        assert all(t is not None and 0.45 <= t <= 0.56 for t in times.values()), (smoothing, times)



def test_per_step_rows_sit_at_as_many_distinct_steps_as_asked():
    """avoidance.hard_steps = n puts the thesis's rows at n distinct horizon steps, the
    first and the last among them, and 0 at every step. (Rounding the geometric spacing
    used to repeat steps near the start and drop the copies: 0 gave 11 of 15 steps, with
    no rows at steps 9, 11, 13 and 14, though the mission files asked for every step.)"""
    from agentd.control.mpc import row_steps

    for Hp in (1, 2, 5, 15, 30):
        assert row_steps(0, Hp).tolist() == list(range(Hp))
        for n in range(1, Hp + 3):
            steps = row_steps(n, Hp)
            assert steps.size == min(n, Hp) and np.all(np.diff(steps) > 0)
            assert steps[0] == 0 and (n == 1 or steps[-1] == Hp - 1)
    assert (row_steps(3, 15) + 1).tolist() == [1, 4, 15]  # the spacing the docs give
    assert (row_steps(5, 15) + 1).tolist() == [1, 2, 4, 8, 15]
    s = MpcSettings(controller=ControllerSettings(), avoidance=AvoidanceSettings(mode="hard", D=0.5, hard_form="per_step", hard_steps=0))
    ctl = AgentController(s, "a", np.zeros(3), 2)
    assert ctl._av_steps.tolist() == list(range(15)) and ctl._n_av == 2 * 15
