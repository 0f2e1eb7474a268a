"""The vehicle's velocity model (two lags in cascade) and its fit from the measured velocity."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agentd.control.lag import TAU_CMD_GRID_S, TAU_VEL_GRID_S, LagFit
from agentd.control.mpc import AgentController
from agentd.control.prediction import input_to_position, lag_prediction, lag_step
from agentd.control.settings import AvoidanceSettings, MpcSettings
from agentd.control.types import NeighborInfo, SolveStatus
from agentd.config.mission import load_mission
from sim.batch.trial import run_trial


def _fine_rollout(T, tau_cmd, tau_vel, v0, w0, U, Hp, sub=4000):
    """The cascade w' = (u - w)/tau_cmd, v' = (w - v)/tau_vel, x' = v by small Euler steps."""
    x, v, w = 0.0, v0, w0
    xs, vs, ws = [], [v], [w]
    dt = T / sub
    for t in range(Hp):
        u = U[min(t, len(U) - 1)]
        for _ in range(sub):
            w_dot = (u - w) / tau_cmd if tau_cmd > 0 else 0.0
            w_now = w if tau_cmd > 0 else u
            v_dot = (w_now - v) / tau_vel
            x += dt * v
            v += dt * v_dot
            w += dt * w_dot
        xs.append(x)
        vs.append(v)
        ws.append(w if tau_cmd > 0 else u)
    return np.array(xs), np.array(vs), np.array(ws)


@pytest.mark.parametrize("tau_cmd,tau_vel", [(0.0, 0.3), (0.15, 0.15), (0.05, 0.4), (0.3, 0.1)])
def test_the_stacked_prediction_is_the_cascade_exactly_discretised(tau_cmd, tau_vel):
    T, Hp, Hu = 0.1, 12, 6
    rng = np.random.default_rng(1)
    U = rng.uniform(-1, 1, Hu)
    v0, w0 = 0.4, -0.2 if tau_cmd > 0 else 0.0
    p = lag_prediction(T, Hp, Hu, tau_cmd, tau_vel)
    s0 = np.array([v0, w0])
    xs, vs, ws = _fine_rollout(T, tau_cmd, tau_vel, v0, w0, U, Hp)
    np.testing.assert_allclose(p.F @ s0 + p.M @ U, xs, atol=2e-4)
    np.testing.assert_allclose(p.G @ s0 + p.V @ U, vs, atol=2e-4)
    if tau_cmd > 0:
        np.testing.assert_allclose(p.Gw @ s0 + p.W @ U, ws, atol=2e-4)


def test_no_lag_is_the_single_integrator_and_a_command_lag_alone_is_the_first_order_lag():
    p = lag_prediction(0.1, 15, 10, 0.0, 0.0)
    np.testing.assert_array_equal(p.M, input_to_position(0.1, 15, 10))
    assert not p.F.any()
    for a, b in zip(lag_step(0.1, 0.3, 0.0), lag_step(0.1, 0.0, 0.3)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("T", [0.1, 0.02, 0.01])
def test_the_fit_s_closed_forms_are_the_model_s_own_step(T):
    """The candidate bank writes the velocity row of lag_step in closed form: the two agree."""
    from agentd.control.lag import _bank

    pairs, a_vv, a_vw, b_v, _tc = _bank(T)
    for j in range(0, len(pairs), 7):
        A, B, _C, _D = lag_step(T, *pairs[j])
        np.testing.assert_allclose([a_vv[j], a_vw[j], b_v[j]], [A[0, 0], A[0, 1], B[0]], rtol=0, atol=1e-12)


def _fly_cascade(fit, tau_cmd, tau_vel, n=120, T=0.1, seed=0):
    """Commands that change every few ticks, flown through the exact cascade."""
    A, B, _C, _D = lag_step(T, tau_cmd, tau_vel)
    rng = np.random.default_rng(seed)
    s = np.zeros((2, 3))
    u = np.zeros(3)
    for _ in range(n):
        if rng.random() < 0.3:
            u = np.clip(u + rng.normal(0.0, 0.5, 3), -1.0, 1.0)
        v_before = s[0].copy()
        s = A @ s + np.outer(B, u)
        fit.sample(v_before, s[0], u)
    return fit


@pytest.mark.parametrize("pair", [(0.0, 0.0), (0.0, TAU_VEL_GRID_S[20]), (0.1, TAU_VEL_GRID_S[12]), (0.3, TAU_VEL_GRID_S[5])])
def test_the_fit_finds_a_cascade_on_its_grid_exactly(pair):
    """A plant that is one of the candidates scores zero and is chosen; the kinematic
    point (0, 0) is one of them, and the fit leaves a model that is right alone."""
    fit = _fly_cascade(LagFit(0.1), *pair)
    assert fit.score(pair) < 1e-20
    assert fit.best((0.5, 0.5)) == pair
    assert fit.best(pair) is None
    if pair != (0.0, 0.0):
        assert fit.best((0.0, 0.0)) == pair


def test_the_fit_waits_for_excitation_and_samples():
    fit = LagFit(0.1)
    for _ in range(50):  # hovering: the command is the velocity, nothing to learn from
        fit.sample(np.zeros(3), np.zeros(3), np.zeros(3))
    assert fit.best((0.5, 0.5)) is None
    fit = _fly_cascade(LagFit(0.1), 0.1, 0.3, n=2)
    assert fit.best((0.5, 0.5)) is None  # two ticks are too few, whatever they showed


def test_the_fit_predicts_the_quadrotor_better_than_any_first_order_lag():
    """The 12-state quadrotor under its velocity controller (three poles at 10 rad/s): the
    chosen pair predicts its path over 1 s at least twice as well as the best first-order
    lag of the grid does (the measured gain behind the model, agentd/control/lag.py)."""
    from sim.plants.dynamic import DynamicPlant

    T, H, n = 0.1, 10, 300
    plant = DynamicPlant.at([0.0, 0.0, 1.0])
    rng = np.random.default_rng(3)
    fit = LagFit(T)
    u = np.zeros(3)
    X, V, Us = [plant.position_m.copy()], [plant.velocity_m_s.copy()], []
    for _ in range(n):
        if rng.random() < 0.3:
            u = np.clip(u + rng.normal(0.0, 0.5, 3) * np.array([1.0, 1.0, 0.0]), -1.0, 1.0)
        plant.step(u, T)
        fit.sample(V[-1], plant.velocity_m_s, u)
        Us.append(u.copy())
        X.append(plant.position_m.copy())
        V.append(plant.velocity_m_s.copy())
    X, V, Us = np.array(X), np.array(V), np.array(Us)
    chosen = fit.best((9.0, 9.0))
    assert chosen is not None and chosen[0] > 0  # a command lag: the tilt loop shows

    def p95_error(tau_cmd, tau_vel):
        A, B, C, D = lag_step(T, tau_cmd, tau_vel)
        a_w = math.exp(-T / tau_cmd) if tau_cmd > 0 else 0.0
        w = np.zeros(3)
        errs = []
        for k in range(n - H):
            if k >= 50:  # after the fit has settled; each prediction flies the commands really sent
                s, x = np.stack([V[k], w]), X[k].copy()
                worst = 0.0
                for j in range(H):
                    x = x + C @ s + D * Us[k + j]
                    s = A @ s + np.outer(B, Us[k + j])
                    worst = max(worst, float(np.linalg.norm((x - X[k + j + 1])[:2])))
                errs.append(worst)
            w = a_w * w + (1.0 - a_w) * Us[k]
        return float(np.percentile(errs, 95))

    best_first_order = min(p95_error(0.0, tv) for tv in TAU_VEL_GRID_S[::3])
    assert p95_error(*chosen) < 0.5 * best_first_order, (chosen, best_first_order)


def test_the_controller_learns_the_quadrotor_and_its_tube_stays_small():
    """One agent flown through the 12-state quadrotor back and forth past a neighbour: the
    model takes a command lag, and the tube (what the model misses) stays within 3 cm once
    learned, where the first-order model left 5-10 cm (docs/safety.md, "Vehicles that lag")."""
    from sim.plants.dynamic import DynamicPlant

    ctl = AgentController(MpcSettings(avoidance=AvoidanceSettings(D=0.5)), "a", np.zeros(3), 1)
    plant = DynamicPlant.at([0.0, 0.0, 1.0])
    tubes = []
    for k in range(120):
        goal = np.array([2.0 if (k // 30) % 2 == 0 else -2.0, 0.0, 0.0])
        other = NeighborInfo("b", goal + np.array([0.0, 3.0, 1.0]), np.array([0.0, 3.0, 0.0]), None, age_ticks=0)
        res = ctl.step(k, plant.position_m, [other], plant.velocity_m_s)
        assert res.status is SolveStatus.SOLVED, res.solver_status
        plant.step(res.command_m_s, 0.1)
        if k >= 20:
            tubes.append(ctl.tracking_error_m)
    assert ctl.tau_cmd_s in TAU_CMD_GRID_S and ctl.tau_cmd_s > 0
    assert 0.05 <= ctl.tau_cmd_s + ctl.tau_s <= 0.6
    assert max(tubes) < 0.03, max(tubes)


def test_a_vehicle_that_stops_lagging_gets_the_kinematic_model_back_and_still_solves():
    """A cascade learned, then a plant that flies its commands exactly (a driver swapped,
    say): the fit comes back to (0, 0) once it has forgotten the lag, and every tick after
    still solves (the rest rows of the command's lag are freed, not left at their last
    values, which made the kinematic model's QP infeasible)."""
    s = MpcSettings(avoidance=AvoidanceSettings(D=0.5))
    ctl = AgentController(s, "a", np.zeros(3), 1)
    A, B, _C, _D = lag_step(0.1, 0.15, TAU_VEL_GRID_S[15])
    state = np.zeros((2, 3))
    x = np.array([0.0, 0.0, 1.0])
    kinematic_from = None
    for k in range(560):
        goal = np.array([2.0 if (k // 25) % 2 == 0 else -2.0, 0.0, 0.0])
        other = NeighborInfo("b", goal + np.array([0.0, 3.0, 1.0]), np.array([0.0, 3.0, 0.0]), None, age_ticks=0)
        res = ctl.step(k, x, [other], state[0])
        assert res.status is SolveStatus.SOLVED, (k, res.solver_status)
        u = res.command_m_s
        if k < 60:  # the cascade
            x = x + _D * u + _C @ state
            state = A @ state + np.outer(B, u)
        else:  # the kinematic point
            x = x + 0.1 * u
            state = np.stack([u, u])
        if k == 59:
            assert ctl.tau_cmd_s > 0
        if kinematic_from is None and ctl.tau_s == 0.0 and k >= 60:
            kinematic_from = k
    # the old lag's errors weigh on every candidate until forgotten (about 5 s each), so the
    # way back walks down through ever smaller first-order lags: about 42 s here
    assert kinematic_from is not None and kinematic_from < 540, kinematic_from
    assert ctl.tau_cmd_s == 0.0 and ctl.tracking_error_m < 1e-9


def test_a_switch_from_a_cascade_straight_to_no_lag_frees_the_rest_rows():
    """The command lag's rest rows, w(k+Hu-1) = 0, are equality rows while the model has
    one; a model with no lag at all must free them (with zero coefficients and the old
    bounds, the QP would ask 0 = w's old free response: infeasible)."""
    ctl = AgentController(MpcSettings(avoidance=AvoidanceSettings(D=0.5)), "a", np.zeros(3), 1)
    nb = NeighborInfo("b", np.array([2.0, 3.0, 1.0]), np.array([0.0, 3.0, 0.0]), None, age_ticks=0)
    ctl._set_model(0.15, 0.2)
    v = np.array([0.6, 0.0, 0.0])
    res = ctl.step(0, np.array([0.0, 0.0, 1.0]), [nb], v)
    res = ctl.step(1, np.array([0.06, 0.0, 1.0]), [nb], v)  # a moving vehicle: w's rest row binds
    assert res.status is SolveStatus.SOLVED, res.solver_status
    ctl._set_model(0.0, 0.0)
    res = ctl.step(2, np.array([0.12, 0.0, 1.0]), [nb], res.command_m_s)
    assert res.status is SolveStatus.SOLVED, res.solver_status


def test_a_model_switch_that_leaves_the_qp_infeasible_is_solved_again_not_a_fallback(tmp_path):
    """Generated row-gates, 8 agents, seed 2, on the 12-state quadrotor: at tick 3 agent a7
    learns its lag (0.15 s, 0.16 s); under the new model the shifted plan is not at rest
    and its changes exceed the rate bound of the new last command, and with the planes
    tight the QP was infeasible (DAQP and OSQP agreed): the agent fell back and the fleet
    never formed. Solved again without the rest rows and with the shifted plan's rate
    bounds, the tick flies a plan (the planes in full) and says so."""
    from sim.plants import PlantSpec
    from sim.batch.scenarios import write_scenarios

    (path,) = write_scenarios(["row-gates"], [8], [2], tmp_path)
    m = load_mission(path, overrides=["sim.max_steps=12"])
    seen = []
    orig = AgentController._finish

    def spy(self, sol, k, *a, **kw):
        res = orig(self, sol, k, *a, **kw)
        seen.append((self.id, k, res.status, res.solver_status))
        return res

    AgentController._finish = spy
    try:
        r = run_trial(m, m.sim.seed, plant=PlantSpec(kind="dynamic"))
    finally:
        AgentController._finish = orig
    assert r.fallbacks.sum() == 0, [s for s in seen if s[2] is SolveStatus.FALLBACK]
    again = [s for s in seen if "solved again" in s[3]]
    assert again and all(s[2] is not SolveStatus.FALLBACK for s in again)
