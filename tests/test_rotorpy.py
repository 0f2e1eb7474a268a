"""The optional rotorpy plant and driver (extra ``[rotorpy]``): rotorpy's multirotor (the
AscTec Hummingbird parameter set) in its velocity abstraction, checked as a plant
(hover, a velocity step, frames), against our dynamic plant, as a daemon driver, and the
one-line error when rotorpy is missing."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rotorpy", reason="needs the [rotorpy] extra: pip install '.[rotorpy]'")

from agentd.control.errors import InvalidSettings  # noqa: E402
from drivers.rotorpy_driver import RotorpyDriverSettings  # noqa: E402
from drivers.base import driver_class  # noqa: E402
from drivers.rotorpy_driver import RotorpyDriver  # noqa: E402
from sim.plants.dynamic import DynamicPlant  # noqa: E402
from sim.plants import PlantSpec, make_plant  # noqa: E402
from sim.plants.rotorpy_plant import RotorpyPlant, hover_rotor_speeds  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
START = (1.0, -2.0, 1.5)
EAST = np.array([1.0, 0.0, 0.0])


class Clock:
    """A settable wall clock for the driver."""

    def __init__(self, t: float = 1000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def step_response(plant, command=EAST, duration_s: float = 2.0, dt_s: float = 0.005):
    """Times, velocities and positions of ``plant`` flying the held ``command`` from hover."""
    n = int(round(duration_s / dt_s))
    t = np.arange(n + 1) * dt_s
    v, p = [plant.velocity_m_s], [plant.position_m]
    for _ in range(n):
        plant.step(command, dt_s)
        v.append(plant.velocity_m_s)
        p.append(plant.position_m)
    return t, np.array(v), np.array(p)


def crossing(t, y, level: float) -> float:
    """First time ``y`` reaches ``level`` (linear between samples)."""
    i = int(np.argmax(y >= level))
    assert i > 0 and y[i] >= level, f"never reaches {level}"
    return float(t[i - 1] + (level - y[i - 1]) * (t[i] - t[i - 1]) / (y[i] - y[i - 1]))


def figures(t, vx, ref: float = 1.0) -> dict:
    """10-90 % rise time (s), overshoot (fraction of the step) and steady-state error (m/s,
    the mean over the last 0.5 s) of a velocity step from 0 to ``ref``."""
    return {
        "rise_s": crossing(t, vx, 0.9 * ref) - crossing(t, vx, 0.1 * ref),
        "overshoot": float(vx.max() - ref) / ref,
        "error_m_s": float(ref - vx[t >= t[-1] - 0.5].mean()),
    }


# --------------------------------------------------------------------------- the plant


def test_hover_is_an_equilibrium():
    plant = RotorpyPlant.at(START)
    w0 = hover_rotor_speeds(plant.params, plant.vehicle.g)
    assert w0 == pytest.approx(np.full(4, 469.2), abs=0.1)  # rotorpy's own default, 1788.53 rad/s, climbs away
    plant.step(np.zeros(3), 2.0)
    assert plant.steps == 400
    # measured: drift and speed below 1e-15 (the start is an exact hover of the model)
    assert np.allclose(plant.position_m, START, atol=1e-6)
    assert np.allclose(plant.velocity_m_s, 0.0, atol=1e-6)
    assert plant.rotor_speeds_rad_s == pytest.approx(w0, abs=1e-3)
    assert abs(plant.yaw_rad) < 1e-9 and plant.tilt_rad < 1e-9


@pytest.mark.parametrize(("rate_hz", "limit_errors"), [(200.0, True), (1000.0, True), (200.0, False)])
def test_a_velocity_step_east_is_tracked(rate_hz, limit_errors):
    plant = RotorpyPlant.at(START, rate_hz=rate_hz, limit_errors=limit_errors)
    t, v, p = step_response(plant)
    f = figures(t, v[:, 0])
    # measured (200 Hz and 1 kHz alike), with the error limits: rise 0.193 s, overshoot 7.9 %,
    # height within 6 mm; without (rotorpy as it is): rise 0.159 s, overshoot 10.9 %, height
    # within 1.3 cm. Both settle 0.044 m/s short: rotorpy's velocity loop is a P loop
    # (k_v = 10 1/s) against its rotor drag.
    rise, overshoot = ((0.13, 0.27), (0.03, 0.13)) if limit_errors else ((0.10, 0.23), (0.06, 0.16))
    assert rise[0] <= f["rise_s"] <= rise[1], f
    assert overshoot[0] <= f["overshoot"] <= overshoot[1], f
    assert 0.0 < f["error_m_s"] <= 0.07, f
    # only east: no sideways motion, the height held, heading east
    assert np.abs(v[:, 1]).max() < 1e-9
    assert np.abs(p[:, 2] - START[2]).max() < 0.03
    assert abs(plant.yaw_rad) < 1e-9


def test_frames_are_world_enu():
    for command in ([0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]):
        plant = RotorpyPlant.at(START)
        plant.step(np.array(command), 1.0)
        moved = plant.position_m - np.array(START)
        axis = int(np.argmax(np.abs(command)))
        assert np.sign(moved[axis]) == np.sign(command[axis]) and abs(moved[axis]) > 0.6
        assert np.all(np.abs(np.delete(moved, axis)) < 0.02)
        assert abs(plant.yaw_rad) < 1e-9  # heading east throughout


def test_the_remainder_is_carried_and_the_yaw_rate_ignored():
    a, b = RotorpyPlant.at(START), RotorpyPlant.at(START)
    a.step(EAST, 0.5)
    for dt in [0.0013, 0.0071, 0.0004, 0.0112] * 12 + [0.5 - 12 * 0.02]:
        b.step(EAST, dt, yaw_rate_rad_s=1.0)
    assert a.steps == b.steps == 100
    assert np.allclose(a.position_m, b.position_m, atol=1e-9)
    assert abs(b.yaw_rad) < 1e-9  # rotorpy's velocity abstraction holds the heading at east


def test_the_error_limits_keep_a_large_diagonal_step_tame():
    """rotorpy's velocity loop as it is: a step of 0.75 m/s or more off the x/y axes drives
    rotor commands below zero (clipped), which unbalances the yaw torque; the vehicle yaws
    and tilts far and climbs before it recovers. The error limits (the default) prevent it."""
    a = math.radians(22.5)
    command = np.array([math.cos(a), math.sin(a), 0.0])
    _, v, p = step_response(RotorpyPlant.at(START, limit_errors=False), command)
    dz = p[:, 2] - START[2]
    # measured, raw: a 0.34 m climb (yaw 0.8 rad, tilt 71 deg at worst), 0.21 m of it kept
    # (a velocity loop has no height to return to), then the velocity tracked
    assert 0.2 < dz.max() < 0.5 and abs(dz[-1] - 0.21) < 0.05
    assert np.allclose(v[-1], 0.956 * command, atol=0.02)
    # measured, limited: the height within 2.3 cm, tilt 30 deg, yaw 0.12 rad at worst
    plant = RotorpyPlant.at(START)
    tilt = yaw = 0.0
    z = []
    for _ in range(300):
        plant.step(command, 0.01)
        tilt, yaw = max(tilt, plant.tilt_rad), max(yaw, abs(plant.yaw_rad))
        z.append(plant.position_m[2])
    assert np.abs(np.array(z) - START[2]).max() < 0.05
    assert tilt < math.radians(33.0) and yaw < 0.2
    assert np.allclose(plant.velocity_m_s, 0.956 * command, atol=0.02)


def test_bad_rates_and_commands_are_refused():
    for rate in (0.0, 5.0, 6000.0, float("nan"), True):
        with pytest.raises(InvalidSettings, match="rate_hz"):
            RotorpyPlant.at(START, rate_hz=rate)
    plant = RotorpyPlant.at(START)
    with pytest.raises(ValueError):
        plant.step(EAST, -0.1)
    with pytest.raises(ValueError):
        plant.step([float("nan"), 0.0, 0.0], 0.1)


def test_make_plant_builds_it():
    plant = make_plant(PlantSpec(kind="rotorpy", rate_hz=250.0), START)
    assert isinstance(plant, RotorpyPlant) and plant.rate_hz == 250.0
    assert np.allclose(plant.position_m, START)


def test_rotorpy_and_our_dynamic_plant_agree_on_a_step():
    """The same 1 m/s step east on our 12-state model (generic_1kg) and on rotorpy."""
    t, v_ours, p_ours = step_response(DynamicPlant.at(START, "generic_1kg"))
    _, v_rp, p_rp = step_response(RotorpyPlant.at(START))
    ours, rp = figures(t, v_ours[:, 0]), figures(t, v_rp[:, 0])
    # both reach the command: measured errors 0.000 (ours) and 0.044 m/s (rotorpy's drag
    # against its P loop)
    assert abs(ours["error_m_s"]) <= 0.02 and abs(rp["error_m_s"]) <= 0.07, (ours, rp)
    assert abs(v_ours[-1, 0] - 1.0) <= 0.02 and abs(v_rp[-1, 0] - 1.0) <= 0.07
    # rotorpy is the quicker (measured rise 0.19 s against our 0.42 s with the velocity
    # poles at 10 rad/s, 0.70 s with them at 6 rad/s), ours does not overshoot
    assert rp["rise_s"] < ours["rise_s"] and ours["overshoot"] < 0.02
    # positions after 3 s: measured 0.023 m apart (2.724 against 2.700 m: rotorpy ahead by
    # its quicker rise, then falling behind at 0.956 m/s); 0.22 m with our poles at 6 rad/s.
    # Bound: 0.3 m.
    gap = np.abs(p_rp[-1] - p_ours[-1])
    assert gap[0] < 0.3 and np.all(gap[1:] < 0.03), gap


# --------------------------------------------------------------------------- the driver


def test_the_driver_flies_and_lands_on_the_ground():
    assert driver_class("rotorpy") is RotorpyDriver
    clk = Clock()
    d = RotorpyDriver(RotorpyDriverSettings(command_timeout_s=0.5), (0.0, 0.0, 5.0), clock=clk)
    assert d.settings.rate_hz == 200.0
    d.start()
    for _ in range(20):  # 1 s of ticks at 20 Hz, a command each
        d.send_velocity(np.array([0.4, -0.2, 0.0]), yaw_rate_rad_s=0.5)
        clk.t += 0.05
    s = d.state()
    assert s.healthy and s.flying
    # measured: (0.341, -0.169) m from the start, the height within 1 cm
    assert s.position_m[0] > 0.25 and s.position_m[1] < -0.12 and abs(s.position_m[2] - 5.0) < 0.02
    assert s.velocity_m_s[0] > 0.33 and s.velocity_m_s[1] < -0.16
    assert abs(s.yaw_rad) < 1e-3  # the 0.5 rad/s asked is ignored (measured 1.2e-4 rad of coupling)
    x_before = s.position_m[:2].copy()
    d.land()
    clk.t += 3.0  # measured: 1.27 m down (at 0.46 m/s, rotorpy's drag), still descending
    s = d.state()
    assert s.flying and 3.3 < s.position_m[2] < 3.9 and s.velocity_m_s[2] < -0.4
    clk.t += 60.0  # a long gap: the ground stops it, it does not sink through
    s = d.state()
    assert not s.flying and s.detail == "landed"
    assert s.position_m[2] == 0.0 and s.velocity_m_s[2] == 0.0
    assert np.linalg.norm(s.position_m[:2] - x_before) < 0.1  # it braked and came down: 0.048 m (measured)
    d.send_velocity(np.array([1.0, 0.0, 0.0]))  # ignored once landed
    clk.t += 1.0
    assert d.state().position_m[2] == 0.0 and not d.state().flying
    d.close()
    d.close()


def test_the_driver_lands_with_fine_ticks_too():
    clk = Clock()
    d = RotorpyDriver(RotorpyDriverSettings(rate_hz=400.0), (2.0, 3.0, 0.6), clock=clk)
    d.start()
    d.land()
    for _ in range(200):  # 50 Hz ticks: landed means on the ground, not 2 cm above it
        clk.t += 0.02
        s = d.state()
        if not s.flying:
            break
    assert not s.flying and s.position_m[2] == 0.0 and s.velocity_m_s[2] == 0.0
    assert np.allclose(s.position_m[:2], [2.0, 3.0], atol=1e-3)
    d.close()


# --------------------------------------------------------------------------- without rotorpy


def test_without_rotorpy_the_error_names_the_extra():
    code = """
import sys
sys.modules["rotorpy"] = None  # as if it were not installed
from drivers.base import DriverError, driver_class
from sim.plants import PlantSpec, make_plant
from agentd.control.errors import InvalidSettings
try:
    driver_class("rotorpy")
except DriverError as e:
    print("driver:", e)
try:
    make_plant(PlantSpec(kind="rotorpy"), (0.0, 0.0, 1.0))
except InvalidSettings as e:
    print("plant:", e)
driver_class("kinematic")  # the other drivers still work
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 3 and lines[2] == "ok", out.stdout
    for line in lines[:2]:
        assert "rotorpy is not installed" in line and "[rotorpy]" in line, line
        assert "pip install 'dmpc-agentd[rotorpy]'" in line, line
    assert lines[0].startswith("driver: driver 'rotorpy' needs a library that is not installed")
