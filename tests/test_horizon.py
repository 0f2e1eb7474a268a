"""Plans too short for the vehicle: the controller says so (AgentController.horizon_caveat),
and so do the batch simulator, `agentd sim` and a real daemon over Zenoh."""

from __future__ import annotations

import logging
import math
import threading

import numpy as np
import pytest

from agentd.bus.fleet import FleetBus
from agentd.bus.transport import open_session
from agentd.config.machine_settings import DaemonSettings, MachineConfig, ZenohSettings
from agentd.config.mission import load_mission
from agentd.control.mpc import HORIZON_LAGS, AgentController
from agentd.control.settings import AvoidanceSettings, ControllerSettings, MpcSettings
from agentd.runtime.daemon import Daemon
from agentd.tools.launch import free_port
from drivers.kinematic import KinematicDriver, KinematicDriverSettings
from fleetlib import MISSIONS
from sim.batch.trial import run_trial, trial_summary
from sim.plants import PlantSpec


def _controller(T: float, Hu: int, tau_s: float, **avoidance) -> AgentController:
    c = ControllerSettings(T=T, Hp=max(15, Hu), Hu=Hu, velocity_tau_s=tau_s, identify_velocity_lag=False)
    return AgentController(MpcSettings(controller=c, avoidance=AvoidanceSettings(**avoidance)), "a1", np.zeros(3), 0)


def test_plans_that_must_rest_before_twice_the_lag_are_named_with_the_horizon_that_is_enough():
    T, tau = 0.05, 0.3
    short = _controller(T, 10, tau).horizon_caveat()
    assert short is not None
    assert "controller.Hu = 10 steps at T = 0.05 s" in short and "0.45 s ahead" in short and "0.30 s" in short
    # the horizon it asks for: the first whose window (Hu - 1) T is HORIZON_LAGS lags
    need = math.ceil(HORIZON_LAGS * tau / T - 1e-9) + 1
    assert f"Hu = {need} with Hp >= Hu" in short and f"control_horizon_s = {need * T:.2f}" in short
    assert _controller(T, need, tau).horizon_caveat() is None  # and it is enough
    assert _controller(T, need - 1, tau).horizon_caveat() is not None  # one step less is not
    # the kinematic point brakes at once; the thesis's rows do not make plans end at rest
    assert _controller(T, 10, 0.0).horizon_caveat() is None
    assert _controller(T, 10, tau, hard_form="per_step").horizon_caveat() is None


def _generated(tmp_path, T: float) -> tuple[str, list[str]]:
    """A generated mission nobody tuned (sim.batch.scenarios: grid-line, 2 agents) and the
    overrides that fly it at ``T`` with the thesis's horizons in steps, Hp = 15 and Hu = 10."""
    from sim.batch.scenarios import generate

    p = tmp_path / "grid-line-n2.toml"
    p.write_text(generate("grid-line", 2, 0).toml())
    return str(p), [f"controller.T={T}", f"controller.horizon_s={15 * T:g}", f"controller.control_horizon_s={10 * T:g}"]


@pytest.mark.parametrize("T, says", [(0.05, True), (0.1, False)])
def test_the_batch_simulator_reports_a_learned_lag_that_the_plans_are_too_short_for(tmp_path, T, says):
    """The 12-state quadrotor: its lag is learned in flight (the default identify_velocity_lag).
    Hu = 10 steps is 0.45 s of plan at T = 0.05 s, too short for it; at T = 0.1 s it is
    not (the generated missions' figures: docs/results/generalization.md)."""
    m = load_mission(*_generated(tmp_path, T))
    assert (m.mpc.controller.Hp, m.mpc.controller.Hu) == (15, 10)
    r = run_trial(m, 0, plant=PlantSpec(kind="dynamic"))
    s = trial_summary(r, 0)
    assert (s["horizon_caveat"] is not None) is says, s["horizon_caveat"]
    if says:
        assert s["horizon_caveat"].startswith("controller.Hu = 10 steps at T = 0.05 s")


def test_a_daemon_says_once_when_its_plans_are_too_short_for_its_model(caplog):
    """A real daemon over Zenoh on loopback, with a lag set in the mission: one warning
    after its first tick, not one per tick, and the figure in its summary."""
    m = load_mission(MISSIONS / "swap-square-4.toml",
                     ["avoidance.mode=hard", "avoidance.hard_form=planes", "avoidance.margin=0", "controller.T=0.05",
                      "controller.velocity_tau_s=0.3", "controller.identify_velocity_lag=false"])
    z = ZenohSettings(listen=(f"tcp/127.0.0.1:{free_port()}",))
    session = open_session(z)
    try:
        with caplog.at_level(logging.WARNING, logger="agentd.daemon"), \
                FleetBus(session, m.fleet, m.ids[0], m.ids) as bus:
            driver = KinematicDriver(KinematicDriverSettings(), m.agents[0].start_m)
            driver.start()
            d = Daemon(MachineConfig(agent_id=m.ids[0], mission=m, zenoh=z, daemon=DaemonSettings(start="now")), driver, bus)
            d.run(threading.Event(), max_ticks=6)
            summary = d.summary()
    finally:
        session.close()
    said = [r.getMessage() for r in caplog.records if "every plan ends at rest" in r.getMessage()]
    assert len(said) == 1, said
    assert said[0].startswith(f"controller.Hu = {m.mpc.controller.Hu} steps at T = 0.05 s")
    assert summary["model"]["tau_s"] == 0.3 and summary["model"]["horizon_caveat"] == said[0]


def test_agentd_launch_puts_the_caveat_in_its_summary(tmp_path):
    """`agentd launch` with real daemons, a router and the simulated plants as separate
    processes on loopback: the daemons' stats carry their model and its caveat, and the
    launch summary repeats it for the operator."""
    import json
    import subprocess

    from fleetlib import ROOT, agentd_argv, set_args

    mission, over = _generated(tmp_path, 0.05)
    over += ["controller.velocity_tau_s=0.3", "controller.identify_velocity_lag=false"]
    r = subprocess.run(agentd_argv("launch", mission, "--duration", "1", "--quiet", "--workdir", str(tmp_path / "work"),
                                   *set_args(over)), cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout)
    assert summary["horizon_caveat"].startswith("controller.Hu = 10 steps at T = 0.05 s"), summary.get("horizon_caveat")
    for a in ("a1", "a2"):
        model = summary["per_agent"][a]["model"]
        assert model["tau_cmd_s"] == 0.0 and model["tau_s"] == 0.3 and model["horizon_caveat"] == summary["horizon_caveat"]
        assert 0.2 <= model["a_scale"] <= 1.0
    assert "agentd launch: warning: controller.Hu = 10 steps" in r.stderr, r.stderr[-2000:]
    log = (tmp_path / "work" / "a1.log").read_text()
    assert log.count("every plan ends at rest") == 1, log[-2000:]


def test_the_acceleration_bound_falls_while_the_vehicle_strays_and_comes_back_after():
    """AgentController._adapt_acceleration: while the tube exceeds the buffer the rate rows'
    bound halves every A_HALVING_S down to A_SCALE_MIN of vehicle_a_max; within half the
    buffer it comes back over A_RECOVERY_S. A mission's own a_max and the kinematic point
    are left alone. The bound reaches the QP: a plan from rest starts no faster."""
    from agentd.control.mpc import A_HALVING_S, A_RECOVERY_S, A_SCALE_MIN

    T = 0.1
    ctl = _controller(T, 10, 0.3)
    b = ctl.settings.avoidance.buffer_m
    ctl.tracking_error_m = 2 * b
    for _ in range(int(round(A_HALVING_S / T))):
        ctl._adapt_acceleration()
    assert ctl.a_scale == pytest.approx(0.5)
    for _ in range(100):
        ctl._adapt_acceleration()
    assert ctl.a_scale == pytest.approx(A_SCALE_MIN)
    ctl.tracking_error_m = 0.75 * b  # between half the buffer and the buffer: held
    ctl._adapt_acceleration()
    assert ctl.a_scale == pytest.approx(A_SCALE_MIN)
    ctl.tracking_error_m = 0.0
    for _ in range(int(round(A_RECOVERY_S / T)) - 1):
        ctl._adapt_acceleration()
    assert A_SCALE_MIN < ctl.a_scale < 1.0
    ctl._adapt_acceleration()
    assert ctl.a_scale == pytest.approx(1.0)
    # the first input of a plan from rest, a neighbour 6 m away to meet, with the bound at its floor and at full
    from agentd.control.types import NeighborInfo

    first = []
    for scale in (A_SCALE_MIN, 1.0):
        c = _controller(T, 10, 0.3)
        c.a_scale = scale
        b_at = NeighborInfo("a2", np.array([3.0, 0.0, 1.0]), np.zeros(3), np.zeros((10, 3)))
        res = c.step(0, np.array([-3.0, 0.0, 1.0]), [b_at], velocity_m_s=np.zeros(3))
        first.append(float(np.abs(res.commands_m_s[0, :2]).max()))
    a = c.settings.controller.vehicle_a_max
    assert first[0] <= (A_SCALE_MIN + (1 - A_SCALE_MIN) * T / A_RECOVERY_S) * a * T + 1e-6, first
    assert first[1] > 2 * first[0], first
    # not adapted: the kinematic point, and a mission that sets its own a_max
    for c in (_controller(T, 10, 0.0), AgentController(MpcSettings(controller=ControllerSettings(
            T=T, Hp=15, Hu=10, velocity_tau_s=0.3, identify_velocity_lag=False, a_max=2.0)), "a1", np.zeros(3), 0)):
        c.tracking_error_m = 1.0
        c._adapt_acceleration()
        assert c.a_scale == 1.0
