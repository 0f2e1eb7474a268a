"""The safety-relevant defaults, fixed by value.

Every number and policy here is written out literally, so that changing a default that
decides how close vehicles may come, how long a silent one may fly on, or what a daemon
does when something fails is a deliberate edit of this file, not a side effect. Then the
defaults are flown: a mission with only the keys the mission reference (docs/reference/mission.md) marks required (the thesis's
square swap of four) in the batch simulator.
"""

from __future__ import annotations

import math

import pytest

from agentd.control.settings import AvoidanceSettings, ConnectivitySettings, ControllerSettings, SolverSettings, Workspace
from agentd.config.machine import load_machine
from agentd.config.machine_settings import DaemonSettings, ZenohSettings
from drivers.bebop import BebopDriverSettings
from drivers.dynamic import DynamicDriverSettings
from drivers.kinematic import KinematicDriverSettings
from drivers.mavlink import MavlinkDriverSettings
from drivers.mavsdk_driver import MavsdkDriverSettings
from drivers.rotorpy_driver import RotorpyDriverSettings
from agentd.config.mission import FaultSettings, SimSettings, load_mission

# --------------------------------------------------------------------------- the mission's defaults


def test_avoidance_defaults():
    a = AvoidanceSettings()
    assert a.mode == "hard"  # constraint rows only: the soft field is not needed to make progress (docs/safety.md)
    assert a.hard_form == "planes"  # separating half-planes at every step, safe by construction (docs/safety.md)
    assert a.planes
    assert a.D == 0.5  # the safety distance every result is judged against (m)
    assert a.buffer_m == 0.05  # each agent's position error, as the others see it, that the planes absorb (m)
    assert a.right_hand_deg == 20.0  # planes turned counter-clockwise where there is room: pairs pass on the right
    assert a.deadlock_s == 1.0  # no progress for 1 s while a plane holds: follow that plane on the right
    assert a.margin == 0.0  # nothing kept beyond D + the buffers inside the controller
    assert a.avoid == "heard"  # every agent heard on the bus is avoided, not only the graph neighbours
    # the thesis's rows, when hard_form = per_step | average:
    assert a.hard_steps == 3  # per_step rows at 3 horizon steps only (1, 4, 15 of 15), not at every one
    assert a.hard_shape == "squared"  # the thesis's linearised squared distance (the tangent is more conservative)
    assert a.linearization == "shifted_plan"  # linearising at U = 0 fails against moving neighbours
    assert a.k_d == 10.0  # the soft field's gain (mode soft | both): how hard agents push each other away
    assert a.swirl_deg == 0.0  # no turned repulsion
    assert a.gain_eps == 0.02 and a.gain_cap == 1e4  # the soft gain's clamp below D + 2 cm and its cap


def test_input_bound_and_solver_defaults():
    c = ControllerSettings()
    assert c.u_min == (-1.0, -1.0, -1.0) and c.u_max == (1.0, 1.0, 1.0)  # m/s per axis: how far a silent vehicle gets per second
    assert c.a_max == 0.0  # no input-rate bound of the mission's own ...
    assert c.vehicle_a_max == 5.0  # ... but the quadrotor class's 5 m/s^2 once the model lags (a kinematic point: none)
    assert (c.beta, c.gamma) == (0.0, 0.0) and c.convergence_time_s == 0.5  # weights from a 0.5 s time constant, any T
    assert c.velocity_tau_s == 0.0  # the vehicle takes the commanded velocity at once (the thesis's model); planes keep a tube for the rest
    s = SolverSettings()
    assert s.time_limit_s == 0.0  # no wall-clock limit in the mission (the daemon adds solve_budget)
    assert s.max_iter == 4000  # OSQP iterations before a solve counts as cut short
    assert s.accept_inaccurate is True  # a "solved inaccurate" result is flown rather than braking
    assert s.accept_residual == 1e-2  # a cut-short iterate up to ~1 cm off its safety rows is flown; else brake
    assert s.slack_weight == 1e3  # price of violating a safety row: too low and D is traded for tracking


def test_connectivity_room_sim_and_fault_defaults():
    cn = ConnectivitySettings()
    assert cn.mode == "none" and cn.E == 2.25  # no connectivity maintenance unless asked for; E in m when it is
    w = Workspace()
    assert w.min_m == (-math.inf,) * 3 and w.max_m == (math.inf,) * 3  # no room bounds unless the mission gives them
    sim = SimSettings()
    assert sim.formation_tolerance_m == 0.05  # what "formed" means (m): looser hides a fleet that never settles
    assert sim.settle_s == 2.0  # the formation must be held this long after it is reached, safely (s)
    assert sim.max_steps == 400  # a trial that has not formed by then failed
    assert sim.neighbor_noise_std_m == 0.0  # perfect perception unless the mission adds noise
    assert not FaultSettings().any  # no injected faults unless the mission asks for them


# --------------------------------------------------------------------------- the daemon's policies


def test_daemon_policy_defaults():
    d = DaemonSettings()
    assert d.start == "command"  # a daemon does not fly until the fleet's start command
    assert d.stale_limit_ticks == 5  # a neighbour silent for more than 5 ticks is stale
    assert d.stale_policy == "hold"  # stale: hover; "obstacle" let a blind pair come to 0.17 m in the cut swap
    assert d.lost_policy == "obstacle"  # lost: keep clear of where it was (and where its blind flight can take it)
    assert d.unhealthy_policy == "land"  # a driver that reports itself unhealthy lands its vehicle
    assert d.stale_clearance_m == 0.2  # extra room (m) kept from a stale or lost neighbour, on top of D
    assert d.blind_flight_s == 0.5  # how long a silent neighbour's vehicle is assumed to fly on its last setpoint (s)
    assert d.state_max_age_s == 0.1  # a measurement older than this (s) is not republished as if it were new
    assert d.solve_budget == 0.5  # a solve may take half of T; a cut-short one is flown only if close to feasible
    assert d.same_tick is False  # each tick uses its neighbours' earlier messages, as the batch simulator does


def test_zenoh_defaults():
    z = ZenohSettings()
    assert z.lease_s == 3.0  # a frozen peer is declared lost after this (s): until then it is only stale
    assert z.multicast_scouting is False  # nothing leaves the endpoints named in the machine file


# --------------------------------------------------------------------------- the vehicles' own timeouts


def test_simulated_drivers_brake_a_stale_command():
    # a velocity command older than this (s) is replaced by zero: how long a vehicle whose
    # daemon died flies on, blind (the batch simulator's vehicle_timeout_s default too)
    assert KinematicDriverSettings().command_timeout_s == 0.5
    assert DynamicDriverSettings().command_timeout_s == 0.5
    assert RotorpyDriverSettings().command_timeout_s == 0.5
    # the neighbours assume at least that much blind flight of a silent simulated vehicle
    assert DaemonSettings().blind_flight_s >= KinematicDriverSettings().command_timeout_s


def test_landing_speed_of_the_simulated_drivers():
    from drivers.plant_driver import LAND_SPEED_M_S

    assert LAND_SPEED_M_S == 0.5  # m/s: how fast a landed-on-failure plant descends (and reaches the floor)


def test_px4_driver_defaults():
    for s in (MavlinkDriverSettings(), MavsdkDriverSettings()):
        assert s.command_timeout_s == 0.5  # a velocity older than this (s) is streamed as zero
        assert s.heartbeat_timeout_s == 1.0  # no heartbeat this long (s): unhealthy, so unhealthy_policy acts
        assert s.setpoint_rate_hz == 20.0  # the offboard stream (Hz); PX4 drops offboard below 2 Hz
        assert s.climb_speed_m_s == 0.5  # take-off climb (m/s)


def test_bebop_driver_defaults():
    b = BebopDriverSettings()
    assert b.command_timeout_s == 0.2  # a velocity older than this (s) is sent as zeros: the Bebop has no watchdog
    assert b.mocap_timeout_s == 0.3  # no motion-capture pose this long (s): unhealthy
    assert b.link_timeout_s == 1.0  # nothing from the drone this long (s): unhealthy
    assert b.pcmd_rate_hz == 40.0  # PCMD stream (Hz)
    assert b.max_tilt_deg == 10.0  # set on the drone at start: caps its acceleration
    assert b.max_vertical_speed_m_s == 0.7  # set on the drone at start (m/s)
    assert b.response_tau_s == 0.5  # the velocity loop makes the drone's velocity follow the command with this lag (s)
    assert b.velocity_gain == 2.0  # the loop's gain on the velocity error from its reference (1/s)


def test_emulated_vehicles_blind_flight():
    px4 = pytest.importorskip("sim.emulators.px4")
    bebop = pytest.importorskip("sim.emulators.bebop")
    e = px4.EmulatorSettings()
    assert e.offboard_loss_timeout_s == 1.0  # PX4's COM_OF_LOSS_T: an emulated PX4 flies its last setpoint this long (s)
    assert e.offboard_min_rate_hz == 2.0  # OFFBOARD is refused below this setpoint rate (Hz)
    assert e.max_speed_m_s == 5.0  # the emulated vehicle's speed limit (m/s)
    assert bebop.BebopEmulatorSettings().link_timeout_s == 5.0  # an emulated Bebop flies its last PCMD this long without a link (s)


# --------------------------------------------------------------------------- the files resolve to them

#: the thesis's square swap of four (swap-square-4) with only the keys the mission reference marks
#: required: a 2 m square at z = 1, each agent to the opposite corner, T = 0.1, Hp 15, Hu 10
REQUIRED_ONLY_SWAP = """\
[mission]
name = "swap-square-4-required-keys"

[controller]
T = 0.1
Hp = 15
Hu = 10

[[agents]]
id = "a1"
start = [0.0, 0.0, 1.0]
offset = [1.0, 1.0, 0.0]

[[agents]]
id = "a2"
start = [2.0, 0.0, 1.0]
offset = [-1.0, 1.0, 0.0]

[[agents]]
id = "a3"
start = [2.0, 2.0, 1.0]
offset = [-1.0, -1.0, 0.0]

[[agents]]
id = "a4"
start = [0.0, 2.0, 1.0]
offset = [1.0, -1.0, 0.0]
"""


@pytest.fixture
def required_only(tmp_path):
    path = tmp_path / "swap-square-4-required-keys.toml"
    path.write_text(REQUIRED_ONLY_SWAP)
    return path


def test_a_mission_with_only_the_required_keys_gets_these_defaults(required_only):
    m = load_mission(required_only)
    assert m.mpc.avoidance == AvoidanceSettings() and m.mpc.connectivity == ConnectivitySettings()
    assert m.mpc.controller.solver == SolverSettings() and m.mpc.workspace == Workspace() and m.mpc.obstacles == ()
    assert (m.mpc.controller.u_min, m.mpc.controller.u_max) == ((-1.0,) * 3, (1.0,) * 3)
    # beta from the 0.5 s time constant at this T, Hp, Hu (agentd/control/tuning.py), gamma 1
    from agentd.control.tuning import first_input_gain

    c = m.mpc.controller
    assert c.gamma == 1.0 and first_input_gain(c.T, c.Hp, c.Hu, c.Hw, c.beta, c.gamma, at_rest=True) == pytest.approx(2.0)
    assert m.sim == SimSettings() and not m.faults.any
    assert all(a.listens_to == tuple(b.id for b in m.agents if b.id != a.id) and a.controlled for a in m.agents)


def test_a_machine_file_with_only_the_required_keys_gets_these_policies(required_only, tmp_path):
    machine = tmp_path / "a1.toml"
    machine.write_text(f'mission = "{required_only.name}"\n\n[agent]\nid = "a1"\n')
    cfg = load_machine(machine)
    assert cfg.driver == "kinematic"  # the simulated plant, never a real vehicle, unless the file says so
    assert cfg.daemon == DaemonSettings() and cfg.zenoh == ZenohSettings()


@pytest.mark.parametrize("seed", [1, 2])
def test_the_defaults_fly_the_square_swap_safely(required_only, seed):
    from sim.batch.trial import run_trial

    m = load_mission(required_only)
    r = run_trial(m, seed)  # max_steps and the settle period from the mission's defaults
    assert r.violation_steps() == 0 and r.min_pair_distance_m() >= m.mpc.avoidance.D, (
        f"closest pair {r.min_pair_distance_m():.3f} m < D = {m.mpc.avoidance.D} m on {r.violation_steps()} ticks")
    assert r.reached_step is not None, f"no formation in {r.steps} steps (error {r.formation_error_m[-1]:.3f} m)"
    assert r.min_pair_distance_continuous_m() >= m.mpc.avoidance.D  # between the ticks too (the referee)
