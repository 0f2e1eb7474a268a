"""Typed, frozen settings of one agent's MPC, validated when built.

Every field is a key of the mission file (declared with :func:`agentd.control.keys.key`:
type, unit, default, bounds, meaning), in the tables ``[controller]``,
``[controller.adaptive_beta]``, ``[controller.solver]``, ``[avoidance]``, ``[connectivity]``,
``[workspace]``, ``[[obstacles]]``. The same objects are built by the mission loader for the
batch simulator and for the daemon, so both run the very same controller. A bad value is an
:class:`InvalidSettings` naming the key.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Annotated, Literal

from pydantic import AfterValidator

from .backends import BACKEND_MODULES, installed_backends
from .errors import InvalidSettings
from .keys import Bool, Bounds3, Float, Int, Str, Vec2, Vec3Axes, key, settings

Mode = Literal["none", "hard", "soft", "both"]


@settings("controller.adaptive_beta")
class AdaptiveBeta:
    """Adaptive tracking weight (thesis 5.1).

    beta(e) = beta_max - (beta_max - beta_min) * e / e_r for e < e_r, beta_min otherwise,
    where e = ||z_i - q_i|| (m) is the agent's local consensus error at the current tick.
    """

    enabled: Bool = key(False, doc="use the adaptive weight instead of beta")
    beta_min: Float = key(20.0, gt=0, unit="1/m^2", doc="weight far from the formation (cost units)")
    beta_max: Float = key(100.0, gt=0, unit="1/m^2", doc="weight at the formation")
    e_r: Float = key(3.0, gt=0, unit="m", doc="error level at and beyond which beta = beta_min")

    def __post_init__(self) -> None:
        if self.beta_max < self.beta_min:
            raise InvalidSettings("beta_max", "must be >= beta_min")

    def beta(self, error_m: float) -> float:
        if error_m >= self.e_r:
            return self.beta_min
        return self.beta_max - (self.beta_max - self.beta_min) * error_m / self.e_r


def _backend(name: str) -> str:
    installed = installed_backends()
    if name not in BACKEND_MODULES:
        raise InvalidSettings("", f"must be one of {', '.join(BACKEND_MODULES)} (installed here: {', '.join(installed)}); got {name!r}")
    if name not in installed:
        raise InvalidSettings("", f"{name!r} is not installed here (pip install {BACKEND_MODULES[name]}); installed: {', '.join(installed)}")
    return name


@settings("controller.solver")
class SolverSettings:
    """The QP solver, its options, and the exact-penalty weight of the slack variables."""

    eps_abs: Float = key(1e-4, gt=0, doc="absolute tolerance (OSQP; ProxQP and PIQP take it too)")
    eps_rel: Float = key(1e-4, ge=0, doc="relative tolerance (OSQP; ProxQP and PIQP take it too)")
    max_iter: Int = key(4000, ge=1, doc="iteration limit per solve (in the backend's own iterations)")
    check_termination: Int = key(5, ge=1, doc="OSQP checks convergence every this many iterations")
    rho: Float = key(0.1, gt=0, doc="OSQP's initial ADMM step (adapted during the solve)")
    alpha: Float = key(1.6, gt=0, lt=2, doc="OSQP's relaxation parameter")
    time_limit_s: Float = key(0.0, ge=0, unit="s", doc="wall-clock limit per solve (OSQP and DAQP only); 0 = none")
    slack_weight: Float = key(1e3, gt=0, doc="L1 penalty per unit of slack (rows and cost are normalised)")
    accept_inaccurate: Bool = key(True, doc='use a "solved inaccurate" result instead of braking')
    accept_residual: Float = key(1e-2, ge=0, doc="use an iteration/time-limited iterate whose primal residual is below this "
                                                  "(normalised rows, ~m); else brake")
    slack_set: Bool = key(True, doc="DAQP, the thesis's rows: solve without the slacks first, then with those the shifted plan or the multipliers "
                                    "call for; an answer is taken only when it meets the whole QP's optimality conditions, "
                                    "else the whole QP is solved (the same optimum, see agentd.control.qp.SlackSet). "
                                    "false: the whole QP every tick")
    backend: Annotated[Str, AfterValidator(_backend)] = key(
        "daqp", doc="QP solver: osqp (ADMM, sparse), daqp (dual active set, dense), proxsuite (ProxQP, dense), piqp (proximal "
                    "interior point, dense); see agentd.control.qp. Must be installed")


#: (the horizon in steps, the same in seconds): a file gives one of each pair (ControllerSettings)
HORIZONS_IN_SECONDS = (("Hp", "horizon_s"), ("Hu", "control_horizon_s"))


@settings("controller")
class ControllerSettings:
    """The MPC of one agent: model, horizons, cost and input bounds."""

    T: Float = key(0.1, gt=0, unit="s", required=True, doc="sampling period")
    Hp: Int = key(15, ge=1, unit="steps", required=True, unless="horizon_s", doc="prediction horizon")
    Hu: Int = key(10, ge=1, unit="steps", required=True, unless="control_horizon_s", doc="control horizon, 1 <= Hu <= Hp")
    horizon_s: Float = key(0.0, ge=0, le=3600, unit="s", doc="the prediction horizon in seconds instead of Hp: Hp = "
                                                               "round(horizon_s / T), so that another T keeps it; 0 = Hp")
    control_horizon_s: Float = key(0.0, ge=0, le=3600, unit="s", doc="the control horizon in seconds instead of Hu: Hu = "
                                                                       "round(control_horizon_s / T); 0 = Hu")
    Hw: Int = key(1, ge=1, unit="steps", doc="first predicted step entering the tracking cost, 1 <= Hw <= Hp")
    architecture: Literal["decentralized", "distributed"] = key("distributed", doc="decentralized: neighbours' positions held "
                                                                "constant over the horizon; distributed: their shared plans")
    reference: Literal["local_consensus", "predefined_path"] = key("local_consensus", doc="where the formation centre comes from")
    neighbor_prediction: Literal["shifted_plan", "constant_input"] = key("shifted_plan", doc="how a neighbour's motion is predicted")
    beta: Float = key(0.0, ge=0, doc="tracking weight (used when adaptive_beta is off); 0 with gamma 0 = from convergence_time_s")
    gamma: Float = key(0.0, ge=0, unit="s^2/m^2", doc="input weight (cost units); 0 with beta 0 = from convergence_time_s")
    convergence_time_s: Float = key(0.5, gt=0, unit="s", doc="with beta = gamma = 0: the time constant of the unconstrained "
                                                              "closed loop, u(k) = -e(k)/tau, whatever T, Hp, Hu")
    u_min: Vec3Axes = key((-1.0, -1.0, -1.0), unit="m/s", doc="lower input bound, world ENU")
    u_max: Vec3Axes = key((1.0, 1.0, 1.0), unit="m/s", doc="upper input bound, world ENU")
    smoothing_s: Float = key(0.3, ge=0, unit="s", doc="move suppression: the cost weighs the command's change as the tracking "
                                                      "error times (smoothing_s^2 / T)^2 per step (the same at any T); 0 = none")
    a_max: Float = key(0.0, ge=0, unit="m/s^2", doc="largest change of the input per second on every axis; 0 = none (a kinematic point)")
    vehicle_a_max: Float = key(5.0, ge=0, unit="m/s^2", doc="with a_max = 0: the bound used once the prediction model has a "
                                                             "velocity lag (set in velocity_tau_s or learned), the quadrotor "
                                                             "class's; down to a fifth of it while the vehicle strays from its "
                                                             "model beyond the buffer; 0 = none")
    velocity_tau_s: Float = key(0.0, ge=0, unit="s", doc="the vehicle's velocity follows the command as a first-order lag of this "
                                                          "time constant in the prediction model; 0 = at once (the thesis's single integrator)")
    identify_velocity_lag: Bool = key(True, doc="learn the vehicle's velocity response online from the measured velocity: two lags "
                                                "in cascade, the command's (0 .. 0.4 s) and the velocity's (0 .. 1 s), the best of a grid "
                                                "of candidates over about 5 s (agentd/control/lag.py); velocity_tau_s is the start")
    adaptive_beta: AdaptiveBeta = key(factory=AdaptiveBeta)
    solver: SolverSettings = key(factory=SolverSettings)
    weights_tau_s: Float = key(0.0, internal=True, doc="set by MpcSettings when beta and gamma came from convergence_time_s (then "
                                                        "the controller solves beta again for its share of the consensus reference)")

    def __post_init__(self) -> None:
        for name, secs in HORIZONS_IN_SECONDS:
            if getattr(self, secs) > 0:  # horizons in seconds: the steps follow from T
                steps = math.floor(getattr(self, secs) / self.T + 0.5)  # the nearest step, halves up
                if not 1 <= steps <= 100_000:
                    raise InvalidSettings(secs, f"{getattr(self, secs):g} s at T = {self.T:g} s is {steps} steps; "
                                                "expected 1 to 100000")
                object.__setattr__(self, name, steps)
        for name in ("Hu", "Hw"):
            if getattr(self, name) > self.Hp:
                raise InvalidSettings(name, f"must be <= Hp ({self.Hp}); got {getattr(self, name)}")
        if (self.beta == 0) != (self.gamma == 0):  # one given: the other keeps its old default, 1
            object.__setattr__(self, "beta" if self.beta == 0 else "gamma", 1.0)
        if not all(lo < hi for lo, hi in zip(self.u_min, self.u_max)):
            raise InvalidSettings("u_max", f"must be > u_min on every axis; got {self.u_min} .. {self.u_max}")


@settings("avoidance")
class AvoidanceSettings:
    """Collision avoidance among agents and with fixed cylinders, horizontal (x, y)."""

    mode: Mode = key("hard", doc="none | hard (constraint rows) | soft (penalty) | both")
    D: Float = key(0.5, gt=0, unit="m", doc="safety distance between agent centres; to an obstacle's surface")
    hard_form: Literal["planes", "average", "per_step"] = key("planes", doc="planes: separating half-planes at every step, safe by "
                                                              "construction (docs/safety.md); per_step: the thesis's linearised rows "
                                                              "at hard_steps steps; average: one averaged over Hp (thesis)")
    hard_steps: Int = key(3, ge=0, doc="per_step only: rows at this many horizon steps (geometric spacing); 0 = all Hp")
    hard_shape: Literal["squared", "tangent"] = key("squared", doc="thesis's linearised squared distance, or tangent half-space")
    linearization: Literal["zero", "shifted_plan"] = key("shifted_plan", doc="linearise at the shifted previous plan, or U = 0 (thesis)")
    k_d: Float = key(10.0, ge=0, doc="soft penalty gain (thesis k_d)")
    quadratic: Bool = key(False, doc="add the PSD rank-one part of the penalty's Hessian (4.14/4.34)")
    swirl_deg: Float = key(0.0, gt=-90, lt=90, unit="deg", doc="turn the soft repulsion this much counter-clockwise (pass on "
                                                              "the right; breaks symmetric deadlocks)")
    gain_eps: Float = key(0.02, gt=0, unit="m", doc="distance below which d - D is clamped for the soft gain")
    gain_cap: Float = key(1e4, gt=0, doc="cap on the soft gain k_rho")
    avoid: Literal["heard", "neighbors"] = key("heard", doc="avoid every agent heard on the bus, or graph neighbours only")
    margin: Float = key(0.0, ge=0, unit="m", doc="extra distance added to D inside the controller only")
    buffer_m: Float = key(0.05, ge=0, unit="m", doc="planes: bound on each agent's position error as the others see it "
                                                    "(estimate vs truth, perception noise)")
    right_hand_deg: Float = key(20.0, ge=0, lt=90, unit="deg", doc="planes: turn every separating plane this much "
                                                                   "counter-clockwise where the pair has room (pass on the right)")
    deadlock_s: Float = key(1.0, ge=0, unit="s", doc="planes: an agent whose error has not fallen by 5 % (or 1 cm) for this long "
                                                     "(3 times as long within D of its slot; within the buffer it is done, within D in a "
                                                     "moving formation) while a "
                                                     "plane holds it back steers for a sub-goal on the right of that plane for up "
                                                     "to 3 times as long (0 = never)")
    neighbor_slots: Int = key(0, ge=0, doc="planes: neighbour slots in each agent's QP, filled every step with the nearest "
                                           "neighbours in reach (0 = one for every other agent). Fewer than the fleet bounds how "
                                           "far a plan may move per tick (docs/safety.md, \"Neighbour slots\"); below the fewest "
                                           "D allows, the mission is refused")

    @property
    def planes(self) -> bool:
        """Separating half-planes (the rows every predicted step must satisfy) are in the problem."""
        return self.hard and self.hard_form == "planes"

    @property
    def hard(self) -> bool:
        return self.mode in ("hard", "both")

    @property
    def soft(self) -> bool:
        return self.mode in ("soft", "both")


@settings("connectivity")
class ConnectivitySettings:
    """Connectivity maintenance between graph neighbours, full 3D distance."""

    mode: Mode = key("none", doc="none | hard | soft | both")
    E: Float = key(2.25, gt=0, unit="m", doc="maximum distance between graph neighbours")
    k_c: Float = key(1.0, ge=0, doc="soft penalty gain (thesis k_c)")
    quadratic: Bool = key(False, doc="add the PSD rank-one part of the penalty's Hessian (4.19/4.39)")
    gain_eps: Float = key(0.02, gt=0, unit="m", doc="distance below which E - d is clamped for the soft gain")
    gain_cap: Float = key(1e4, gt=0, doc="cap on |k_tau|")

    @property
    def hard(self) -> bool:
        return self.mode in ("hard", "both")

    @property
    def soft(self) -> bool:
        return self.mode in ("soft", "both")


_INF3 = (float("inf"),) * 3


@settings("workspace")
class Workspace:
    """Axis-aligned room (world ENU) that every predicted position must stay in: a hard
    constraint (with a slack, like every safety row, so that the QP stays feasible if the
    agent is already outside). Use -inf / inf for an unbounded side."""

    min_m: Bounds3 = key(tuple(-x for x in _INF3), alias="min", unit="m", doc="lower corner")
    max_m: Bounds3 = key(_INF3, alias="max", unit="m", doc="upper corner")

    def __post_init__(self) -> None:
        if not all(lo < hi for lo, hi in zip(self.min_m, self.max_m)):
            raise InvalidSettings("max", f"must be > workspace.min on every axis; got {self.min_m} .. {self.max_m}")

    @property
    def bounded(self) -> bool:
        return any(abs(v) != float("inf") for v in (*self.min_m, *self.max_m))


@settings("obstacles")
class Obstacle:
    """A fixed vertical cylinder of infinite height (a post or a column)."""

    center_xy_m: Vec2 = key(alias="center", unit="m", doc="the axis, world ENU (x, y)")
    radius_m: Float = key(0.0, ge=0, alias="radius", unit="m", doc="the agent keeps D from the cylinder's surface")


@settings()
class MpcSettings:
    """Everything one agent's controller needs, shared by every agent of a mission."""

    controller: ControllerSettings = key(factory=ControllerSettings)
    avoidance: AvoidanceSettings = key(factory=AvoidanceSettings)
    connectivity: ConnectivitySettings = key(factory=ConnectivitySettings)
    workspace: Workspace = key(factory=Workspace)
    obstacles: tuple[Obstacle, ...] = ()

    def __post_init__(self) -> None:
        c = self.controller
        if self.avoidance.planes and c.Hu < 2:
            raise InvalidSettings("controller.Hu", "must be >= 2 with avoidance.hard_form = planes (its plans end at rest)")
        if c.beta == 0 and c.gamma == 0:
            from .tuning import weights_for_time_constant

            beta = weights_for_time_constant(c.T, c.Hp, c.Hu, c.Hw, c.convergence_time_s, at_rest=self.avoidance.planes)
            object.__setattr__(self, "controller", replace(c, beta=beta, gamma=1.0, weights_tau_s=c.convergence_time_s))
        if self.connectivity.mode != "none" and not self.avoidance.D < self.connectivity.E:
            raise InvalidSettings("connectivity.E", f"must be > avoidance.D ({self.avoidance.D}); got {self.connectivity.E}")
