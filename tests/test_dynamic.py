"""The dynamic plant (sim/plants/quadrotor.py, sim/plants/fbl.py, sim/plants/dynamic.py) and the `dynamic`
driver: known answers (the placed poles, conservation laws, numerical derivatives),
symmetries, the singularity guard, and the 4-agent post mission flown with dynamics."""

from __future__ import annotations

import json
import math
import subprocess
import time

import numpy as np
import pytest

from agentd.control.errors import InvalidSettings
from drivers.dynamic import DynamicDriverSettings
from agentd.config.mission import load_mission
from drivers.base import driver_class
from drivers.dynamic import DynamicDriver
from fleetlib import MISSIONS, ROOT, agentd_argv
from sim.batch.trial import run_trial
from sim.plants.dynamic import DynamicPlant, vehicle_params
from sim.plants.fbl import FblGains, VelocityController, decoupling
from sim.plants import PlantSpec, make_plant
from sim.batch.result import pairwise_distances_3d
from sim.plants.quadrotor import VEHICLES, Mixer, QuadrotorParams, derivative, rk4_step, rk4_step_generic, rotation_columns

VEHICLE_NAMES = sorted(VEHICLES)
P_V = FblGains().velocity_poles_rad_s[0]  # the default triple pole


def fly(plant: DynamicPlant, v_cmd, seconds: float, yaw_rate: float = 0.0, dt: float = 0.001):
    """Step at dt with a held command; (t, states) sampled after each step."""
    n = int(round(seconds / dt))
    t = np.arange(1, n + 1) * dt
    out = np.zeros((n, 12))
    for k in range(n):
        plant.step(v_cmd, dt, yaw_rate)
        out[k] = plant.state
    return t, out


def triple_pole_step(t, p):
    """Unit step response of (s + p)^3 from rest: 1 - (1 + pt + (pt)^2/2) e^(-pt)."""
    return 1.0 - (1.0 + p * t + (p * t) ** 2 / 2.0) * np.exp(-p * t)


def step_figures(t, y):
    """(10-90 % rise time, overshoot, final error) of a unit step response y(t)."""
    rise = t[np.argmax(y >= 0.9)] - t[np.argmax(y >= 0.1)]
    return float(rise), float(y.max() - 1.0), float(y[-1] - 1.0)


# --------------------------------------------------------------------------- the model


@pytest.mark.parametrize("vehicle", VEHICLE_NAMES)
def test_hover_is_an_equilibrium(vehicle):
    p = DynamicPlant.at([1.0, -2.0, 1.5], vehicle, yaw_rad=0.4)
    _, s = fly(p, [0.0, 0.0, 0.0], 3.0)
    drift = np.abs(s - s[0]).max(axis=0)
    assert drift[:3].max() < 1e-9 and drift[3:].max() < 1e-9, drift
    assert abs(p.yaw_rad - 0.4) < 1e-12
    prm = VEHICLES[vehicle]
    assert abs(p.inputs[0] - prm.mass_kg * prm.gravity_m_s2) < 1e-9  # thrust = weight
    assert p.saturated_steps == 0 and p.guard_updates == 0
    w = Mixer(prm).rotor_squares(*p.inputs)
    assert np.allclose(np.sqrt(w), prm.hover_rotor_speed_rad_s)


def test_fast_rk4_is_the_textbook_rk4_and_fourth_order():
    rng = np.random.default_rng(3)
    prm = vehicle_params("generic_1kg", linear_drag_1_s=0.3)
    for _ in range(50):
        s = tuple(rng.uniform(-1, 1, 12))
        u = (float(rng.uniform(0, 20)),) + tuple(rng.uniform(-0.3, 0.3, 3))
        a, b = rk4_step(s, u, 1e-3, prm), rk4_step_generic(s, u, 1e-3, prm)
        assert max(abs(x - y) for x, y in zip(a, b)) < 1e-12
    # global error over 0.5 s falls 16x per halving of h (fourth order), against h = 1e-4
    s0 = (0, 0, 1, 0.5, -0.2, 0.1, 0.3, -0.2, 0.5, 1.0, -2.0, 0.7)
    u = (12.0, 0.01, -0.02, 0.003)

    def run(h):
        s = s0
        for _ in range(int(round(0.5 / h))):
            s = rk4_step(s, u, h, prm)
        return np.array(s)

    ref = run(1e-4)
    e1, e2 = np.abs(run(0.01) - ref).max(), np.abs(run(0.005) - ref).max()
    assert 12.0 < e1 / e2 < 20.0, (e1, e2)


def test_torque_free_motion_conserves_energy_and_world_angular_momentum():
    """Rotors off (u = 0): 1/2 m v^2 + m g z + 1/2 w.I w is constant, and the angular
    momentum in the world frame, R I w, too (this checks Euler's equations and the Euler
    kinematics together: a wrong sign in either breaks the second)."""
    prm = VEHICLES["generic_1kg"]
    m, g = prm.mass_kg, prm.gravity_m_s2
    inertia = np.array(prm.inertia_kg_m2)
    s = (0.0, 0.0, 10.0, 1.0, -0.5, 2.0, 0.2, -0.3, 0.4, 0.8, -0.6, 1.5)

    def energy(s):
        v, w = np.array(s[3:6]), np.array(s[9:12])
        return 0.5 * m * v @ v + m * g * s[2] + 0.5 * w @ (inertia * w)

    def momentum(s):
        r1, r2, r3 = (np.array(c) for c in rotation_columns(*s[6:9]))
        return np.column_stack([r1, r2, r3]) @ (inertia * np.array(s[9:12]))

    e0, l0 = energy(s), momentum(s)
    for _ in range(1000):  # 1 s; pitch stays well away from 90 degrees
        s = rk4_step(s, (0.0, 0.0, 0.0, 0.0), 1e-3, prm)
    assert abs(energy(s) - e0) < 1e-9 * abs(e0)
    assert np.abs(momentum(s) - l0).max() < 1e-9
    assert abs(s[5] - (2.0 - g * 1.0)) < 1e-9  # free fall


def test_work_of_the_thrust_is_the_energy_gained():
    """With thrust and no torque: dE/dt = u1 (R e3 . v) exactly (the energy budget)."""
    prm = VEHICLES["bebop2"]
    m, g = prm.mass_kg, prm.gravity_m_s2
    s = (0.0, 0.0, 1.0, 0.3, 0.0, 0.0, 0.25, 0.1, 0.0, 0.0, 0.0, 0.0)
    u1 = 7.0
    e = lambda s: 0.5 * m * np.dot(s[3:6], s[3:6]) + m * g * s[2]  # noqa: E731 (no rotation: w stays 0)
    work, e0, h = 0.0, e(s), 1e-4
    for _ in range(5000):
        p0 = np.dot(rotation_columns(*s[6:9])[2], s[3:6])
        s = rk4_step(s, (u1, 0.0, 0.0, 0.0), h, prm)
        p1 = np.dot(rotation_columns(*s[6:9])[2], s[3:6])
        work += u1 * 0.5 * (p0 + p1) * h  # trapezoid on the power
    assert abs((e(s) - e0) - work) < 1e-6 * max(1.0, abs(work)), (e(s) - e0, work)


def test_mixer_roundtrip_limits_and_priority():
    prm = VEHICLES["generic_1kg"]
    mx = Mixer(prm)
    rng = np.random.default_rng(5)
    for _ in range(100):
        u = (float(rng.uniform(2, 25)),) + tuple(float(x) for x in rng.uniform(-0.2, 0.2, 3))
        w2 = mx.rotor_squares(*u)
        assert np.allclose(mx.apply(w2), u, atol=1e-9)
        applied, hit = mx.saturate(*u)
        w_applied = np.array(mx.rotor_squares(*applied))
        assert np.all(w_applied >= prm.rotor_speed_min_rad_s**2 - 1e-6)
        assert np.all(w_applied <= prm.rotor_speed_max_rad_s**2 + 1e-6)
        assert hit == (not np.allclose(applied, u))
    # a yaw torque that cannot be had is dropped before thrust and tilt torques are touched
    hover = prm.mass_kg * prm.gravity_m_s2
    (u1, tx, ty, tz), hit = mx.saturate(hover, 0.05, -0.05, 5.0)
    assert hit and abs(tz) < 1e-12 and abs(u1 - hover) < 1e-9 and abs(tx - 0.05) < 1e-12 and abs(ty + 0.05) < 1e-12
    # the X layout: rotor 1 at 45 degrees (front left) lifts the left side: + roll torque
    w = [prm.hover_rotor_speed_rad_s**2] * 4
    w[0] *= 1.1
    assert mx.apply(tuple(w))[1] > 0 and mx.apply(tuple(w))[2] < 0  # + tau_x, nose up (- tau_y)


def test_parameters_are_validated():
    with pytest.raises(InvalidSettings, match="mass_kg"):
        QuadrotorParams("bad", -1.0, 0.1, (1e-3, 1e-3, 2e-3), 1e-6, 1e-8, 0.0, 1000.0)
    with pytest.raises(InvalidSettings, match="cannot lift"):
        QuadrotorParams("weak", 1.0, 0.1, (1e-3, 1e-3, 2e-3), 1e-6, 1e-8, 0.0, 100.0)
    with pytest.raises(InvalidSettings, match="unknown vehicle 'x500'"):
        vehicle_params("x500")
    with pytest.raises(InvalidSettings, match="rate_hz"):
        DynamicPlant(VEHICLES["bebop2"], rate_hz=5.0)
    with pytest.raises(InvalidSettings, match="velocity_poles_rad_s"):
        FblGains(velocity_poles_rad_s=(10.0, -1.0, 10.0))
    with pytest.raises(InvalidSettings, match="plant"):
        PlantSpec(kind="gazebo")


# --------------------------------------------------------------------------- the low-level controller


def _numeric_output_derivatives(s, zeta, eps, w, prm, delta=1e-6):
    """(v''', psi'') by central differences of v'' and psi' along the extended system's flow
    with the inputs w = (u1bar, tx, ty, tz): the check of (2.10)-(2.17) without algebra."""
    m, c, g = prm.mass_kg, prm.linear_drag_1_s, prm.gravity_m_s2

    def vdd(s, zeta, eps):
        r1, r2, r3 = (np.array(k) for k in rotation_columns(*s[6:9]))
        wx, wy = s[9], s[10]
        acc = r3 * zeta / m - np.array([0, 0, g]) - c * np.array(s[3:6])
        return ((wy * r1 - wx * r2) * zeta + r3 * eps) / m - c * acc

    def psid(s):
        ph, th, wy, wz = s[6], s[7], s[10], s[11]
        return (math.sin(ph) * wy + math.cos(ph) * wz) / math.cos(th)

    sdot = np.array(derivative(s, (zeta, w[1], w[2], w[3]), prm))
    sp, sm = tuple(np.array(s) + delta * sdot), tuple(np.array(s) - delta * sdot)
    v3 = (vdd(sp, zeta + delta * eps, eps + delta * w[0]) - vdd(sm, zeta - delta * eps, eps - delta * w[0])) / (2 * delta)
    p2 = (psid(sp) - psid(sm)) / (2 * delta)
    return np.concatenate([v3, [p2]])


@pytest.mark.parametrize("drag", [0.0, 0.4])
def test_decoupling_matrix_and_drift_match_numerical_differentiation(drag):
    prm = vehicle_params("generic_1kg", linear_drag_1_s=drag)
    rng = np.random.default_rng(11)
    for _ in range(40):
        s = tuple(np.concatenate([rng.uniform(-2, 2, 3), rng.uniform(-2, 2, 3), rng.uniform(-0.8, 0.8, 2),
                                  rng.uniform(-3, 3, 1), rng.uniform(-2, 2, 3)]))
        zeta, eps = float(rng.uniform(3, 20)), float(rng.uniform(-5, 5))
        w = np.array([rng.uniform(-20, 20), rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(-0.05, 0.05)])
        delta, b = decoupling(s, zeta, eps, prm)
        num = _numeric_output_derivatives(s, zeta, eps, w, prm)
        assert np.allclose(b + delta @ w, num, rtol=1e-5, atol=1e-5), (b + delta @ w, num)


def test_delta_is_nonsingular_on_the_envelope_with_the_closed_form_determinant():
    """det Delta = zeta^2 cos(phi) / (m^3 Ix Iy Iz cos(theta)) (our derivation): non-zero for
    zeta != 0 and |phi|, |theta| < 90 degrees; sampled on the envelope the controller flies."""
    prm = VEHICLES["bebop2"]
    m, (ix, iy, iz) = prm.mass_kg, prm.inertia_kg_m2
    hover = m * prm.gravity_m_s2
    rng = np.random.default_rng(2)
    worst = np.inf
    for _ in range(2000):
        ph, th = rng.uniform(-np.radians(60), np.radians(60), 2)
        s = (0, 0, 0, *rng.uniform(-5, 5, 3), ph, th, rng.uniform(-np.pi, np.pi), *rng.uniform(-3, 3, 3))
        zeta = float(rng.uniform(0.3, 2.5) * hover)
        delta, _ = decoupling(s, zeta, 0.0, prm)
        det = np.linalg.det(delta)
        want = zeta**2 * math.cos(ph) / (m**3 * ix * iy * iz * math.cos(th))
        assert abs(det - want) <= 1e-9 * abs(want)
        worst = min(worst, np.linalg.svd(delta, compute_uv=False).min())
    assert worst > 0.1, worst  # the smallest singular value on the envelope stays well away from 0


def test_guard_engages_outside_the_envelope_and_never_divides_by_zero():
    prm = VEHICLES["generic_1kg"]
    ctl = VelocityController(prm)
    inside = (0, 0, 1, 0.5, 0, 0, 0.2, -0.1, 0.3, 0.1, 0.1, 0.0)
    ctl.reset(inside)
    u = ctl.update(inside, [1.0, 0.0, 0.0], 0.0, 1e-3)
    assert not ctl.guard_active and all(math.isfinite(x) for x in u)
    cases = {
        "zero thrust": (inside, 0.0),
        "pitch 89 deg": ((0, 0, 1, 0, 0, 0, 0.0, math.radians(89.0), 0, 0, 0.5, 0), None),
        "pitch 90 deg": ((0, 0, 1, 0, 0, 0, 0.0, math.pi / 2, 0, 0, 0.5, 0), None),
        "roll 90 deg": ((0, 0, 1, 0, 0, 0, math.pi / 2, 0.0, 0, 0.5, 0, 0), None),
    }
    for what, (s, zeta) in cases.items():
        ctl.reset(s)
        if zeta is not None:
            ctl.zeta = zeta
        u = ctl.update(s, [1.0, 0.0, 0.0], 0.0, 1e-3)
        assert ctl.guard_active, what
        assert all(math.isfinite(x) and abs(x) < 1e9 for x in u), (what, u)


@pytest.mark.parametrize("vehicle", VEHICLE_NAMES)
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_velocity_step_follows_the_placed_poles(vehicle, axis):
    """A 1 m/s step (inside the saturation) follows the triple pole at -P_V exactly up to
    the 1 kHz zero-order hold: the linearisation is exact. Figures: 10-90 % rise time
    4.22 / P_V = 0.42 s, no overshoot, no steady-state error; the other axes stay put."""
    p = DynamicPlant.at([0.0, 0.0, 2.0], vehicle, yaw_rad=0.3)
    v_cmd = np.zeros(3)
    v_cmd[axis] = 1.0
    t, s = fly(p, v_cmd, 3.0)
    y = s[:, 3 + axis]
    assert np.abs(y - triple_pole_step(t, P_V)).max() < 5e-3
    rise, overshoot, final = step_figures(t, y)
    print(f"\n{vehicle} axis {axis}: rise {rise:.3f} s, overshoot {overshoot:.2e}, error at 3 s {final:.2e}")
    assert abs(rise - 4.22 / P_V) < 0.02 and overshoot < 1e-3 and abs(final) < 1e-3
    others = [k for k in range(3) if k != axis]
    assert np.abs(s[:, [3 + k for k in others]]).max() < 1e-3
    assert abs(p.yaw_rad - 0.3) < 1e-3  # the heading is held while translating
    assert p.saturated_steps == 0 and p.guard_updates == 0


@pytest.mark.parametrize("vehicle", VEHICLE_NAMES)
def test_large_step_is_saturated_to_the_tilt_envelope_without_overshoot(vehicle):
    p = DynamicPlant.at([0.0, 0.0, 2.0], vehicle)
    t, s = fly(p, [5.0, 0.0, 0.0], 3.0)
    tilt = np.degrees(np.abs(s[:, 7]).max())
    y = s[:, 3] / 5.0
    rise, overshoot, final = step_figures(t, y)
    print(f"\n{vehicle} 5 m/s: max tilt {tilt:.2f} deg, rise {rise:.3f} s, overshoot {overshoot:.1e}, "
          f"rotor-saturated steps {p.saturated_steps}, height error {s[:, 2].max() - 2.0:.4f} m")
    assert tilt < 30.5 and overshoot < 1e-3 and abs(final) < 1e-3
    assert np.abs(s[:, 2] - 2.0).max() < 0.01  # the height is held
    assert p.saturated_steps < 20 and p.guard_updates == 0


def test_yaw_rate_is_followed_and_the_heading_held():
    p = DynamicPlant.at([0.0, 0.0, 1.0], "generic_1kg")
    fly(p, [0.0, 0.0, 0.0], 2.0, yaw_rate=0.5)
    assert abs(p.yaw_rad - 1.0) < 0.15  # two poles at -3 rad/s: the heading lags the ramp by 2/3 s x 0.5
    assert abs(p.body_rates_rad_s[2] - 0.5) < 0.05
    fly(p, [0.0, 0.0, 0.0], 3.0)
    held = p.yaw_rad
    fly(p, [0.0, 0.0, 0.0], 1.0)
    assert abs(p.yaw_rad - held) < 1e-3 and abs(p.body_rates_rad_s[2]) < 1e-3
    # yawed to about 1 rad, a command east still flies east (world-frame velocity)
    t, s = fly(p, [1.0, 0.0, 0.0], 3.0)
    assert abs(s[-1, 3] - 1.0) < 1e-3 and abs(s[-1, 4]) < 1e-3


def test_mirror_and_rotation_symmetry():
    """Mirroring the command mirrors the trajectory; rotating the start heading and the
    command by the same angle rotates the trajectory (the model has no preferred direction
    beyond the X layout's inertia, which a rotation by 90 degrees of a symmetric vehicle keeps)."""
    a, b = DynamicPlant.at([0, 0, 1], "generic_1kg"), DynamicPlant.at([0, 0, 1], "generic_1kg")
    _, sa = fly(a, [1.0, 0.5, 0.2], 1.5)
    _, sb = fly(b, [-1.0, 0.5, 0.2], 1.5)
    assert np.allclose(sa[:, 0], -sb[:, 0], atol=1e-9) and np.allclose(sa[:, 1:3], sb[:, 1:3], atol=1e-9)
    psi = 0.9
    c, s_ = math.cos(psi), math.sin(psi)
    rot = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
    v = np.array([0.8, -0.3, 0.1])
    a, b = DynamicPlant.at([0, 0, 1], "generic_1kg"), DynamicPlant.at([0, 0, 1], "generic_1kg", yaw_rad=psi)
    _, sa = fly(a, v, 1.5)
    _, sb = fly(b, rot @ v, 1.5)
    assert np.allclose((rot @ (sa[:, 0:3] - [0, 0, 1]).T).T + [0, 0, 1], sb[:, 0:3], atol=1e-6)


def test_step_carries_the_remainder_and_the_floor_holds():
    a, b = DynamicPlant.at([0, 0, 1], "bebop2"), DynamicPlant.at([0, 0, 1], "bebop2")
    for _ in range(200):
        a.step([0.5, 0, 0], 0.0015)
    b.step([0.5, 0, 0], 0.3)
    assert a.steps == b.steps == 300 and np.allclose(a.state, b.state, atol=1e-12)
    with pytest.raises(ValueError):
        a.step([0, 0, 0], float("nan"))
    g = DynamicPlant.at([0, 0, 0.3], "bebop2", ground_z_m=0.0)
    g.step([0.3, 0.0, -1.0], 2.0)
    assert g.on_ground and g.position_m[2] == 0.0 and np.all(g.velocity_m_s == 0.0)
    g.step([0.0, 0.0, 0.5], 2.0)
    assert g.position_m[2] > 0.3  # and it takes off again


def test_attitude_mode_tilts_and_accelerates_the_right_way():
    """The Bebop emulator's mode: + roll = right side down (moves right), + pitch = nose down
    (moves forward), at heading psi; the vertical speed and the yaw rate follow."""
    p = DynamicPlant.at([0, 0, 1], vehicle_params("bebop2", linear_drag_1_s=0.5), yaw_rad=math.pi / 2)  # facing north
    for _ in range(100):
        p.step_attitude(0.0, math.radians(10), 0.0, 0.0, 0.01)
    assert p.velocity_m_s[1] > 0.5 and abs(p.velocity_m_s[0]) < 0.02 and abs(p.attitude_rad[1] - math.radians(10)) < 0.01
    # towards g tan(tilt) / drag with the drag's 2 s time constant (less the tilt's own rise)
    assert abs(p.velocity_m_s[1] - 9.81 * math.tan(math.radians(10)) / 0.5 * (1 - math.exp(-0.5))) < 0.2
    q = DynamicPlant.at([0, 0, 1], "bebop2", yaw_rad=math.pi / 2)
    for _ in range(50):
        q.step_attitude(math.radians(5), 0.0, 0.3, 0.4, 0.01)
    assert q.velocity_m_s[0] > 0.1  # facing north, right is east
    # first order: the vertical speed with 4 1/s, the yaw rate with 8 1/s, 0.5 s after the command
    assert abs(q.velocity_m_s[2] - 0.4 * (1 - math.exp(-2.0))) < 0.02 and abs(q.body_rates_rad_s[2] - 0.3) < 0.01


def test_make_plant_and_the_kinematic_one_ignores_yaw():
    k = make_plant(PlantSpec(), [1, 2, 3])
    k.step(np.array([1.0, 0, 0]), 0.5, 2.0)
    assert np.allclose(k.position_m, [1.5, 2, 3])
    d = make_plant(PlantSpec(kind="dynamic", vehicle="bebop2", rate_hz=500.0), [1, 2, 3])
    assert isinstance(d, DynamicPlant) and d.params.name == "bebop2" and d.rate_hz == 500.0


# --------------------------------------------------------------------------- the missions with dynamics

# The post missions on a 0.05 s clock (`agentd retime --period 0.05`): at the committed
# T = 0.01 the thesis's tuning needs a plant that reaches 5 m/s at once (docs/results/dynamic.md).
T50 = ("controller.T=0.05", "controller.gamma=75.0", "controller.u_min=-1", "controller.u_max=1")


@pytest.mark.parametrize("name", ["formation-4-post", "formation-4-post-connectivity"])
def test_post_missions_reach_the_formation_with_dynamics_and_no_step_below_D(name):
    m = load_mission(MISSIONS / f"{name}.toml", T50 + ("sim.max_steps=400",))
    r = run_trial(m, 1, plant=PlantSpec(kind="dynamic"), settle_steps=20)
    print(f"\n{name}: formation at step {r.reached_step}, closest pair {r.min_pair_distance_m():.3f} m, "
          f"post clearance {r.min_obstacle_clearance_m():.3f} m")
    assert r.plant == "dynamic" and r.reached_step is not None
    assert r.violation_steps() == 0
    if r.E_m is not None:  # measured: the velocity lag overshoots E = 2.25 by 3.5 cm for 5 steps (kinematic: 0)
        d = pairwise_distances_3d(r.positions_m)
        longest = max(d[:, i, j].max() for i, nbrs in enumerate(r.listens_to) for j in nbrs)
        assert longest < r.E_m + 0.1, longest
    assert r.velocities_m_s is not None and np.abs(r.velocities_m_s).max() > 0.3


def test_sim_command_with_the_dynamic_plant():
    argv = agentd_argv("sim", str(MISSIONS / "formation-4-post.toml"), "--plant", "dynamic", "--vehicle", "bebop2",
                       "--quiet", "--settle-steps", "0", *sum((["--set", x] for x in T50), []))
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["plant"] == {"kind": "dynamic", "vehicle": "bebop2", "rate_hz": 1000.0}
    assert out["successes"] == 1 and out["violation_steps"] == 0 and out["real_time_factor"] > 0
    bad = subprocess.run(agentd_argv("sim", str(MISSIONS / "formation-4-post.toml"), "--plant", "dynamic",
                                     "--plant-rate", "10"), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "rate_hz" in bad.stderr and "Traceback" not in bad.stderr


# --------------------------------------------------------------------------- the driver


def test_dynamic_driver_flies_yaws_lands_and_resumes(tmp_path):
    assert driver_class("dynamic") is DynamicDriver
    state_file = str(tmp_path / "a1.plant.json")
    d = DynamicDriver(DynamicDriverSettings(vehicle="bebop2", state_file=state_file), (1.0, 2.0, 1.0))
    with d:
        st = d.state()
        assert st.healthy and st.flying and np.allclose(st.position_m, [1, 2, 1])
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            d.send_velocity(np.array([0.5, 0.0, 0.0]), 0.3)
            time.sleep(0.02)
        st = d.state()
        assert st.position_m[0] > 1.2 and abs(st.position_m[1] - 2.0) < 0.05
        assert 0.1 < st.velocity_m_s[0] < 0.6 and st.yaw_rad > 0.1  # it turned counter-clockwise
        d.land()
        deadline = time.monotonic() + 6.0
        while d.state().flying and time.monotonic() < deadline:
            time.sleep(0.05)
        st = d.state()
        assert not st.flying and st.position_m[2] < 0.03
        where = st.position_m.copy()
    again = DynamicDriver(DynamicDriverSettings(vehicle="bebop2", state_file=state_file), (1.0, 2.0, 1.0))
    with again:
        assert np.allclose(again.state().position_m[:2], where[:2], atol=0.02)


def test_dynamic_driver_watchdog_brakes():
    d = DynamicDriver(DynamicDriverSettings(command_timeout_s=0.2), (0.0, 0.0, 1.0))
    with d:
        d.send_velocity(np.array([1.0, 0.0, 0.0]))
        time.sleep(1.5)
        st = d.state()
        assert d.timeouts == 1 and abs(st.velocity_m_s[0]) < 0.05 and st.position_m[0] < 0.4
